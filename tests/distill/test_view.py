"""`pipeline view`: a collected episode's fused clouds as a PNG strip and a GIF."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.distill.dataset import DatasetError
from pipeline.distill.view import ViewConfig, episode_clouds, run_view


def test_view_writes_a_strip_and_a_gif_of_an_episode(tiny_dataset, tmp_path, capsys):
    clouds = episode_clouds(tiny_dataset, 1)
    assert clouds.shape[1:] == (1024, 4) and len(clouds) == 5
    assert set(np.unique(clouds[..., 3])) <= {0.0, 1.0} and clouds[..., 3].any()
    out = tmp_path / "views" / "ep1.png"
    main(["view", "--dataset", str(tiny_dataset), "--episode", "1", "--gif", "--out", str(out)])
    printed = capsys.readouterr().out
    assert str(out) in printed and "on the target" in printed
    import matplotlib.image
    from PIL import Image

    image = matplotlib.image.imread(out)
    assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 500
    # The target's points are drawn in red: the strip holds pixels far redder than grey.
    rgb = image[..., :3]
    assert ((rgb[..., 0] - rgb[..., 1]) > 0.4).sum() > 20
    with Image.open(out.with_suffix(".gif")) as gif:
        assert gif.n_frames == len(clouds)
    assert not list(out.parent.glob("*.tmp*"))


def test_view_of_a_missing_episode_or_dataset_says_so(tiny_dataset, tmp_path):
    with pytest.raises(DatasetError, match="no episode 9"):
        run_view(ViewConfig(dataset=tiny_dataset, episode=9, out=tmp_path / "x.png"))
    assert not (tmp_path / "x.png").exists()
    with pytest.raises(DatasetError, match="no LeRobot dataset"):
        run_view(ViewConfig(dataset=tmp_path / "nothing"))

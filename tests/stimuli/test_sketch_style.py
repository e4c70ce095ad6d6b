"""`style = "sketch"` in a study's [build] table renders the stimuli as strokes."""
import numpy as np
import pytest
from PIL import Image

from caristudy_common.errors import BadInput
from stimuli.build import build_set
from stimuli.config import config_from_dict


def _images(folder):
    return {p.name: np.asarray(Image.open(p).convert("L")) for p in sorted((folder / "images").glob("*.png"))}


def test_sketch_style_builds_stroke_images_incrementally(tmp_path):
    build = {"identities": 1, "methods": ["sela"], "size": 128}
    shaded = build_set(config_from_dict(dict(build)), tmp_path / "shaded", workers=1, progress=False)
    sketch_cfg = config_from_dict(dict(build, style="sketch"))
    sketch = build_set(sketch_cfg, tmp_path / "sketch", workers=1, progress=False)
    assert not shaded.failures and not sketch.failures
    shaded_imgs, sketch_imgs = _images(tmp_path / "shaded"), _images(tmp_path / "sketch")
    assert len(sketch_imgs) == 2  # original + sela
    for img in sketch_imgs.values():
        # ink on a white canvas: mostly white, some dark strokes
        assert (img > 245).mean() > 0.7 and (img < 100).mean() > 0.002
    for img in shaded_imgs.values():
        assert (img > 245).mean() < 0.5  # grey background and shaded skin
    again = build_set(sketch_cfg, tmp_path / "sketch", workers=1, progress=False)
    assert again.rendered == 0 and again.generated == 0
    assert _images(tmp_path / "sketch").keys() == sketch_imgs.keys()


def test_unknown_style_is_bad_input():
    with pytest.raises(BadInput, match="render style"):
        config_from_dict({"style": "watercolour"})

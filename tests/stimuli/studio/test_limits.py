"""The page colours quality flags with the thresholds ``quality_flags`` judges with."""
import pytest

from generators import quality
from stimuli.studio.limits import quality_limits


def test_every_threshold_of_ok_reaches_the_page():
    limits = quality_limits()
    assert limits == {"flipped_area_fraction": quality.MAX_FLIPPED_AREA_FRACTION,
                      "new_self_intersections_per_triangle": quality.MAX_NEW_SELF_INTERSECTIONS,
                      "scale_drift": quality.MAX_SCALE_DRIFT,
                      "log_area_ratio_spread": quality.MAX_LOG_AREA_SPREAD,
                      "fixed_tolerance": quality.FIXED_TOLERANCE}


@pytest.mark.parametrize("name", ["MAX_FLIPPED_AREA_FRACTION", "MAX_NEW_SELF_INTERSECTIONS", "FIXED_TOLERANCE"])
def test_a_threshold_missing_from_the_quality_flags_fails_loudly(monkeypatch, name):
    """The page must never fall back on a guess (it once asked for a threshold that did not exist)."""
    monkeypatch.delattr(quality, name)
    with pytest.raises(AttributeError, match=name):
        quality_limits()


def _verdict(flags, limits, n_triangles, expect_fixed):
    """``ok`` from the page's limits, as studio.js judges each flag."""
    return (flags["flipped_area_fraction"] <= limits["flipped_area_fraction"]
            and flags["self_intersections"] <= flags["self_intersections_original"]
            + limits["new_self_intersections_per_triangle"] * n_triangles
            and abs(flags["scale_drift"]) <= limits["scale_drift"]
            and flags["log_area_ratio_spread"] <= limits["log_area_ratio_spread"]
            and (not expect_fixed or flags["fixed_vertex_movement"] <= limits["fixed_tolerance"]))


def test_the_limits_reproduce_the_flags_verdict():
    """A mildly scaled face is ok, one folded over its area is not; the page's limits agree."""
    from generators.faces import load_face_model, study_faces

    faces = load_face_model().faces
    x = study_faces(n=1)[1][0]
    limits = quality_limits()
    centre = x.mean(axis=0)
    folded = x.copy()
    folded[:, 2] = centre[2] - (x[:, 2] - centre[2])       # mirrored in depth: every triangle flips
    for y, expected in ((centre + 1.1 * (x - centre), True), (folded, False)):
        flags = quality.quality_flags(x, y, faces=faces)
        assert flags["ok"] is expected
        assert _verdict(flags, limits, len(faces), expect_fixed=False) is expected

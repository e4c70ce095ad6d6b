"""The pinhole camera (generators.camera) and its two named pixel conventions."""
import numpy as np
import pytest

from generators.camera import CENTRED, CENTRED_OFFSET, CONTINUOUS, Camera


def _camera(size=200, fov=25.0, distance=2.0, yaw_deg=20.0):
    a = np.radians(yaw_deg)
    rotation = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    return Camera.looking_at((0.1, -0.2, 0.3), rotation, distance, size, fov)


def test_the_centre_projects_to_the_image_centre_and_the_field_of_view_to_its_edge():
    cam = _camera(size=200, fov=25.0, distance=2.0)
    np.testing.assert_allclose(cam.project(cam.centre), [100.0, 100.0])
    # a point at the top edge of the field of view (in the camera's frame) lands on row 0
    up = np.tan(np.radians(12.5)) * 2.0
    top = cam.centre + cam.rotation.T @ np.array([0.0, up, 0.0])
    np.testing.assert_allclose(cam.project(top), [100.0, 0.0], atol=1e-9)
    assert cam.depth(cam.centre) == pytest.approx(2.0)
    assert cam.distance == pytest.approx(2.0)


def test_the_two_pixel_conventions_differ_by_half_a_pixel():
    cam = _camera()
    pts = np.random.default_rng(0).normal(scale=0.1, size=(50, 3)) + cam.centre
    np.testing.assert_array_equal(cam.project(pts, CENTRED), cam.project(pts, CONTINUOUS) - CENTRED_OFFSET)
    with pytest.raises(ValueError, match="convention"):
        cam.project(pts, "corner")


@pytest.mark.parametrize("convention", [CONTINUOUS, CENTRED])
def test_rays_through_projected_points_pass_through_the_points(convention):
    cam = _camera()
    pts = np.random.default_rng(1).normal(scale=0.1, size=(20, 3)) + cam.centre
    origins, directions = cam.rays(cam.project(pts, convention), convention)
    p = cam.camera_space(pts)
    along = p[:, 2] / directions[:, 2]                     # the ray parameter reaching the point's depth
    np.testing.assert_allclose(origins + along[:, None] * directions, p, atol=1e-12)


def test_towards_camera_points_at_the_camera():
    cam = _camera()
    pts = np.random.default_rng(2).normal(scale=0.1, size=(10, 3)) + cam.centre
    eye = cam.centre + cam.rotation.T @ (-cam.translation)  # the camera's position in model space
    expected = (eye - pts) / np.linalg.norm(eye - pts, axis=1, keepdims=True)
    np.testing.assert_allclose(cam.towards_camera(pts), expected, atol=1e-12)

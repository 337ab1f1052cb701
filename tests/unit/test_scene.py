"""Declarative simulator scenes (TOML) and the texture registry."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.sim import textures
from services.sim.scene import SceneError, builtin_scene_names, load_scene, parse_scene
from services.vision.camera import R_BODY_CAM_ARDRONE2

PAPER_SCENES = ("bare-wall", "college-room", "gymnasium", "house-frontage")


def test_the_four_paper_scenes_are_built_in_and_load():
    assert set(PAPER_SCENES) <= set(builtin_scene_names())
    for name in PAPER_SCENES:
        scene = load_scene(name)
        assert scene.name == name
        assert scene.faces and scene.description
        assert scene.fast_keypoints is not None
        assert scene.path is not None and scene.path.name == f"{name}.toml"
    assert load_scene("house-frontage").wind.mean_speed_mps == pytest.approx(1.0)
    assert load_scene("college-room").wind.mean_speed_mps == 0.0


def test_takeoff_camera_pose_looks_along_x_from_the_start_position():
    scene = load_scene("college-room")
    T = scene.takeoff_camera_pose()
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.0, 0.9])
    np.testing.assert_allclose(T[:3, 2], [1.0, 0.0, 0.0], atol=1e-12)  # optical axis along world +x
    np.testing.assert_allclose(T[:3, 0], [0.0, -1.0, 0.0], atol=1e-12)  # image right = world -y
    np.testing.assert_allclose(T[:3, 1], [0.0, 0.0, -1.0], atol=1e-12)  # image down = world -z
    np.testing.assert_allclose(R_BODY_CAM_ARDRONE2 @ R_BODY_CAM_ARDRONE2.T, np.eye(3))
    data = {"start": {"position_m": [1.0, 2.0, 0.0], "yaw_rad": math.pi / 2}, "plane": []}
    T2 = parse_scene(data).takeoff_camera_pose(height_m=1.5)
    np.testing.assert_allclose(T2[:3, 3], [1.0, 2.0, 1.5])
    np.testing.assert_allclose(T2[:3, 2], [0.0, 1.0, 0.0], atol=1e-12)


def test_plane_and_box_geometry():
    data = {
        "lighting": {"ambient": 0.5, "directional": 0.5, "direction": [0.0, 0.0, 1.0]},
        "plane": [{"center_m": [4.0, 0.0, 1.5], "size_m": [2.0, 1.0], "yaw_rad": math.pi, "texture": "brick"}],
        "box": [
            {"center_m": [0.0, 0.0, 1.0], "size_m": [2.0, 4.0, 2.0], "texture": "plain"},
            {"center_m": [0.0, 0.0, 1.0], "size_m": [2.0, 4.0, 2.0], "texture": "plain", "inward": True},
        ],
    }
    scene = parse_scene(data)
    wall = scene.faces[0]
    np.testing.assert_allclose(wall.normal, [-1.0, 0.0, 0.0], atol=1e-12)  # faces the origin
    np.testing.assert_allclose(wall.corners_m().mean(axis=0), [4.0, 0.0, 1.5], atol=1e-12)
    np.testing.assert_allclose(wall.v_axis, [0.0, 0.0, -1.0], atol=1e-12)  # texture "down" is down
    assert wall.shade == pytest.approx(0.5)  # vertical: ambient only
    outward = scene.faces[1:7]
    inward = scene.faces[7:13]
    for face in outward:
        centre = face.corners_m().mean(axis=0)
        assert np.dot(face.normal, centre - [0.0, 0.0, 1.0]) > 0  # normals point out of the box
    for face in inward:
        centre = face.corners_m().mean(axis=0)
        assert np.dot(face.normal, centre - [0.0, 0.0, 1.0]) < 0  # a room: normals point inside
    top = next(f for f in outward if f.name.endswith("+z"))
    assert top.shade == pytest.approx(1.0)  # lit from above
    assert next(f for f in inward if f.name.endswith("-z")).shade == pytest.approx(1.0)  # a room's floor


def test_user_scene_file_with_an_image_texture(tmp_path: Path):
    img = (np.indices((40, 60)).sum(axis=0) % 2 * 255).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "poster.png"), img)
    (tmp_path / "mine.toml").write_text(
        """
[scene]
name = "mine"
[[plane]]
center_m = [3.0, 0.0, 1.0]
size_m = [0.6, 0.4]
yaw_rad = 3.141592653589793
texture = { name = "file:poster.png", repeat_m = 0.3 }
"""
    )
    scene = load_scene(tmp_path / "mine.toml")
    spec = scene.faces[0].texture
    assert spec.name == f"file:{tmp_path / 'poster.png'}"
    assert spec.repeat_m == pytest.approx((0.3, 0.2))  # height from the image's aspect 40/60
    tile, aspect = textures.load_texture_file(tmp_path / "poster.png")
    assert tile.shape == (32, 64) and aspect == pytest.approx(40 / 60)


@pytest.mark.parametrize(
    ("data", "fragments"),
    [
        ({"plane": [{"center_m": [0, 0, 1], "size": [1, 1], "texture": "plain"}]}, ["plane[0].size", "size_m", "[m]"]),
        ({"wind": {"mean_speed": 1.0}}, ["wind.mean_speed", "mean_speed_mps", "m/s"]),
        ({"wind": {"mean_speed_mps": "fast"}}, ["wind.mean_speed_mps", "'fast'", "[m/s]"]),
        ({"wind": {"mean_speed_mps": -1.0}}, ["wind.mean_speed_mps", "-1.0", "m/s"]),
        ({"wind": {"correlation_time_s": 0}}, ["wind.correlation_time_s", "[s]"]),
        ({"plane": [{"center_m": [0, 0, 1], "size_m": [1, -2], "texture": "plain"}]}, ["plane[0].size_m", "> 0 m"]),
        ({"plane": [{"center_m": [0, 0], "size_m": [1, 1], "texture": "plain"}]}, ["plane[0].center_m", "3"]),
        ({"plane": [{"center_m": [0, 0, 1], "size_m": [1, 1]}]}, ["plane[0].texture", "missing"]),
        (
            {"plane": [{"center_m": [0, 0, 1], "size_m": [1, 1], "texture": "brik"}]},
            ["plane[0].texture.name", "brik", "brick"],
        ),
        (
            {"floor": {"size_m": [4, 4], "texture": {"name": "grass", "repeat_m": 0}}},
            ["floor.texture.repeat_m", "> 0 m"],
        ),
        ({"floor": {"size_m": [4, 4], "texture": {"name": "file:nope.png"}}}, ["floor.texture.name", "does not exist"]),
        ({"box": [{"center_m": [0, 0, 1], "size_m": [1, 1, 1], "omit": ["top"]}]}, ["box[0].omit", "+z"]),
        ({"box": [{"center_m": [0, 0, 1], "size_m": [1, 1, 1]}]}, ["box[0].texture", "missing"]),
        ({"scene": {"fast_keypoints": [50, 10]}}, ["scene.fast_keypoints"]),
        ({"plane": {"center_m": [0, 0, 1]}}, ["plane", "[[plane]]"]),
        ({"planes": []}, ["planes", "unknown key", "plane"]),
    ],
)
def test_validation_errors_name_the_key_value_and_unit(data, fragments):
    with pytest.raises(SceneError) as exc:
        parse_scene(data, source=Path("/scenes/test.toml"))
    message = str(exc.value)
    assert message.startswith("/scenes/test.toml: ")
    for fragment in fragments:
        assert fragment in message, message


def test_unknown_scene_and_bad_toml(tmp_path: Path):
    with pytest.raises(SceneError, match=r"built-ins: .*college-room"):
        load_scene("no-such-scene")
    bad = tmp_path / "bad.toml"
    bad.write_text("[scene\nname = 1")
    with pytest.raises(SceneError, match="not valid TOML"):
        load_scene(bad)
    with pytest.raises(SceneError, match="does not exist"):
        load_scene(tmp_path / "missing.toml")


def test_registered_textures_are_power_of_two_grey_tiles_and_documented():
    doc = textures.__doc__ or ""
    for name in textures.texture_names():
        tile = textures.get_texture(name)
        assert tile.dtype == np.uint8 and tile.ndim == 2
        h, w = tile.shape
        assert h & (h - 1) == 0 and w & (w - 1) == 0 and max(h, w) <= textures.MAX_TILE_PX
        info = textures.texture_info(name)
        assert info.source and info.licence
        assert f"| {name} " in doc, f"texture {name!r} missing from the sources/licences table"
    # Procedural textures are deterministic.
    assert np.array_equal(textures.noise(), textures.noise())
    assert np.array_equal(textures.books(), textures.books())
    with pytest.raises(textures.TextureError, match="unknown texture 'nope'"):
        textures.get_texture("nope")


def test_register_texture():
    textures.register_texture("test-stripes", lambda: np.tile(np.arange(0, 256, 8, dtype=np.uint8), (16, 1)))
    try:
        tile = textures.get_texture("test-stripes")
        assert tile.shape == (16, 32)
        assert parse_scene({"plane": [{"center_m": [1, 0, 1], "size_m": [1, 1], "texture": "test-stripes"}]})
    finally:
        textures._REGISTRY.pop("test-stripes")
        textures.get_texture.cache_clear()


def test_floor_functions_see_box_tops_and_untextured_floors():
    from services.sim.scene import floor_functions

    data = {
        "floor": {"size_m": [10.0, 10.0], "center_m": [0.0, 0.0], "texture": {"name": "plain"}},
        "box": [{"name": "table", "center_m": [2.0, 0.0, 0.4], "size_m": [1.0, 1.0, 0.8],
                 "texture": {"name": "noise", "repeat_m": 0.5}}],
    }  # fmt: skip
    height, quality = floor_functions(parse_scene(data))
    assert height(0.0, 0.0) == 0.0 and quality(0.0, 0.0) == 0.1  # plain floor: optical flow drops out
    assert abs(height(2.0, 0.0) - 0.8) < 1e-9 and quality(2.0, 0.0) == 1.0  # over the table top
    assert height(2.6, 0.0) == 0.0

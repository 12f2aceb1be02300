"""Tests of patchcl.scene: the JSON scene format and the Newell .bpt reader."""
from __future__ import annotations

import copy
import json
import math
import warnings
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest

from patchcl.scene import (
    DEFAULT_MATERIAL,
    Light,
    Scene,
    SceneError,
    SceneWarning,
    load_bpt,
    load_scene,
    scene_from_dict,
)

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
PROJECT_SCENES = Path(__file__).resolve().parents[1] / "scenes"

# A flat 4x4 grid of control points in the z = 0 plane: point [i][j] = (i, j, 0).
FLAT_PATCH = [[[i, j, 0] for j in range(4)] for i in range(4)]


def base_scene(**top: Any) -> dict:
    scene: dict = {"camera": {"eye": [0, -10, 0], "look_at": [0, 0, 0]}, "objects": []}
    scene.update(top)
    return scene


def bpt_text(patches: list[list[list[float]]], count: int | None = None) -> str:
    """A .bpt file holding `patches`, each a list of 16 points."""
    lines = [str(len(patches) if count is None else count)]
    for points in patches:
        lines.append("3 3")
        lines.extend(" ".join(str(c) for c in point) for point in points)
    return "\n".join(lines) + "\n"


def flat_points(offset: float = 0.0) -> list[list[float]]:
    return [[i, j, offset] for i in range(4) for j in range(4)]


@pytest.fixture
def scene_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A `scenes/` folder under a temporary working directory, so messages say `scenes/...`."""
    monkeypatch.chdir(tmp_path)
    folder = tmp_path / "scenes"
    folder.mkdir()
    return folder


def write_scene(folder: Path, data: dict) -> str:
    (folder / "x.json").write_text(json.dumps(data), encoding="utf-8")
    return "scenes/x.json"


def error_of(folder: Path, data: dict) -> str:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SceneWarning)
        with pytest.raises(SceneError) as info:
            load_scene(write_scene(folder, data))
    return str(info.value)


def surface_points(patches: np.ndarray, samples: int = 65) -> np.ndarray:
    """Points of the Bezier surfaces on a samples x samples grid per patch."""
    t = np.linspace(0.0, 1.0, samples)
    basis = np.stack([(1 - t) ** 3, 3 * t * (1 - t) ** 2, 3 * t * t * (1 - t), t**3], axis=1)
    return np.einsum("ui,vj,pijc->puvc", basis, basis, patches).reshape(-1, 3)


# ---------------------------------------------------------------------------------------------
# .bpt files


@pytest.mark.parametrize("where", ["project", "shared"])
def test_teapot_loads_with_the_known_bounding_box(where: str) -> None:
    teapot = (PROJECT_SCENES if where == "project" else SHARED_DATA) / "teapot.bpt"
    if not teapot.is_file():
        pytest.skip(f"shared data not present: {teapot}")
    patches = load_bpt(teapot)
    assert patches.shape == (32, 4, 4, 3)
    assert patches.dtype == np.float64
    points = surface_points(patches)
    np.testing.assert_allclose(points.min(axis=0), [-3.0, -2.0, 0.0], atol=0.01)
    np.testing.assert_allclose(points.max(axis=0), [3.43, 2.0, 3.15], atol=0.01)


def test_bpt_point_order_is_i_along_u(tmp_path: Path) -> None:
    points = [[k, 10 * k, 100 * k] for k in range(16)]
    path = tmp_path / "one.bpt"
    path.write_text(bpt_text([points]))
    patches = load_bpt(path)
    assert patches.shape == (1, 4, 4, 3)
    assert patches[0, 2, 1].tolist() == [9, 90, 900]  # k = 4*i + j


def test_bpt_allows_blank_lines_and_extra_whitespace(tmp_path: Path) -> None:
    text = bpt_text([flat_points(), flat_points(1.0)]).replace("\n", "\n\n  ").replace(" ", "\t ")
    path = tmp_path / "loose.bpt"
    path.write_text("\n\n" + text + "\n   \n")
    assert load_bpt(path).shape == (2, 4, 4, 3)


def test_bpt_with_zero_patches(tmp_path: Path) -> None:
    path = tmp_path / "none.bpt"
    path.write_text("0\n")
    assert load_bpt(path).shape == (0, 4, 4, 3)


def _bad_point(lines: str, line_index: int, replacement: str) -> str:
    rows = lines.split("\n")
    rows[line_index] = replacement
    return "\n".join(rows)


BPT_ERRORS: list[tuple[str, Callable[[], str], str]] = [
    (
        "short point line",
        lambda: _bad_point(bpt_text([flat_points()]), 16, "1 2"),  # file line 17
        "scenes/teapot.bpt:17: expected 3 numbers, got 2",
    ),
    (
        "truncated",
        lambda: bpt_text([flat_points()] * 5 + [flat_points()[:3]], count=6),
        "scenes/teapot.bpt: unexpected end of file: patch 5 needs 16 points, got 3",
    ),
    (
        "bad header",
        lambda: "thirty-two\n" + bpt_text([flat_points()]).split("\n", 1)[1],
        'scenes/teapot.bpt:1: expected the patch count (one integer >= 0), got "thirty-two"',
    ),
    (
        "negative count",
        lambda: "-1\n",
        'scenes/teapot.bpt:1: expected the patch count (one integer >= 0), got "-1"',
    ),
    ("empty file", lambda: "\n \n", "scenes/teapot.bpt: empty file: expected the patch count"),
    (
        "not bicubic",
        lambda: bpt_text([flat_points()]).replace("3 3", "2 3"),
        "scenes/teapot.bpt:2: only bicubic patches (3 3) are supported, got 2 3",
    ),
    (
        "garbled degree line",
        lambda: bpt_text([flat_points()]).replace("3 3", "3 three"),
        'scenes/teapot.bpt:2: expected the degree line "3 3" of patch 0, got "3 three"',
    ),
    (
        "non-number token",
        lambda: _bad_point(bpt_text([flat_points()]), 2, "1 x 2"),
        'scenes/teapot.bpt:3: expected a number, got "x"',
    ),
    (
        "count too high",
        lambda: bpt_text([flat_points()], count=2),
        "scenes/teapot.bpt: the patch count is 2, but the file holds 1 patches",
    ),
    (
        "count too low",
        lambda: bpt_text([flat_points(), flat_points()], count=1),
        "scenes/teapot.bpt:19: the patch count is 1, but more patches follow",
    ),
    (
        "trailing content",
        lambda: bpt_text([flat_points()]) + "the end\n",
        'scenes/teapot.bpt:19: unexpected content after the last patch: "the end"',
    ),
    (
        "not finite",
        lambda: _bad_point(bpt_text([flat_points()] * 6), 1 + 5 * 17 + 1 + 3, "1 nan 2"),
        "scenes/teapot.bpt: patch 5: control point 3 is not finite",
    ),
    (
        "infinite",
        lambda: _bad_point(bpt_text([flat_points()]), 2, "1 2 -inf"),
        "scenes/teapot.bpt: patch 0: control point 0 is not finite",
    ),
]


@pytest.mark.parametrize("text_of, expected", [c[1:] for c in BPT_ERRORS], ids=[c[0] for c in BPT_ERRORS])
def test_bpt_errors(scene_dir: Path, text_of: Callable[[], str], expected: str) -> None:
    (scene_dir / "teapot.bpt").write_text(text_of())
    with pytest.raises(SceneError) as direct:
        load_bpt("scenes/teapot.bpt")
    assert str(direct.value) == expected
    # The same message comes through a scene that references the file.
    scene = base_scene(objects=[{"bpt": "teapot.bpt"}])
    assert error_of(scene_dir, scene) == expected


def test_missing_bpt_file(scene_dir: Path) -> None:
    with pytest.raises(SceneError) as info:
        load_bpt("scenes/nope.bpt")
    assert str(info.value) == "scenes/nope.bpt: cannot read: [Errno 2] No such file or directory"
    message = error_of(scene_dir, base_scene(objects=[{"bpt": "nope.bpt"}]))
    assert message == (
        "scenes/x.json: objects[0].bpt: cannot read scenes/nope.bpt: [Errno 2] No such file or directory"
    )


# ---------------------------------------------------------------------------------------------
# Loading scenes


def test_bpt_resolves_against_the_scene_folder(scene_dir: Path) -> None:
    (scene_dir / "two.bpt").write_text(bpt_text([flat_points(), flat_points(5.0)]))
    data = base_scene(objects=[{"name": "pair", "bpt": "two.bpt"}, {"patches": [FLAT_PATCH]}])
    scene = load_scene(write_scene(scene_dir, data))
    assert scene.path == "scenes/x.json"
    assert scene.patches.shape == (3, 4, 4, 3)
    assert scene.patches.dtype == np.float64 and scene.patches.flags.c_contiguous
    assert scene.patches[1, 0, 0].tolist() == [0, 0, 5]
    assert [(o.name, o.first_patch, o.count) for o in scene.objects] == [("pair", 0, 2), ("objects[1]", 2, 1)]


def test_full_example_loads(scene_dir: Path) -> None:
    (scene_dir / "teapot.bpt").write_text(bpt_text([flat_points()]))
    data = {
        "image": {"width": 320, "height": 200, "background": [0.1, 0.2, 0.3]},
        "camera": {"eye": [3.6, -10.2, 5.7], "look_at": [0.2, 0, 1.4], "up": [0, 0, 1], "fov_y": 35, "near": 1},
        "lights": [
            {"type": "ambient", "color": [1, 1, 1], "intensity": 0.12},
            {"type": "distant", "to_light": [0, 3, 4], "color": [1, 0.5, 1], "intensity": 1.0},
            {"type": "point", "position": [0, 0, 10], "intensity": 50},
        ],
        "materials": {
            "glaze": {"color": [0.85, 0.55, 0.30], "ka": 1.0, "kd": 0.8, "ks": 0.45,
                      "specular_color": [1, 1, 1], "exponent": 40},
            "matte": {"ks": 0},
        },
        "objects": [
            {"name": "teapot", "bpt": "teapot.bpt", "material": "glaze",
             "transform": {"scale": 1.0, "rotate": [90, 0, 0, 1], "translate": [0, 0, 0]}},
            {"patches": [FLAT_PATCH, FLAT_PATCH], "material": "matte"},
        ],
    }
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a clean scene warns about nothing
        scene = load_scene(write_scene(scene_dir, data))
    assert (scene.width, scene.height, scene.background) == (320, 200, (0.1, 0.2, 0.3))
    assert scene.camera.fov_y == 35 and scene.camera.near == 1
    assert [light.kind for light in scene.lights] == ["ambient", "distant", "point"]
    assert scene.lights[1].to_light == pytest.approx((0, 0.6, 0.8))
    assert scene.lights[1].color == (1, 0.5, 1)
    assert scene.lights[2].position == (0, 0, 10) and scene.lights[2].intensity == 50
    assert [m.name for m in scene.materials] == ["glaze", "matte"]
    assert scene.materials[0].exponent == 40 and scene.materials[0].ks == 0.45
    assert scene.patch_material.dtype == np.int32
    assert scene.patch_material.tolist() == [0, 1, 1]
    assert scene.warnings == ()


def test_defaults(scene_dir: Path) -> None:
    scene = load_scene(write_scene(scene_dir, base_scene(objects=[{"patches": [FLAT_PATCH]}])))
    assert (scene.width, scene.height, scene.background) == (512, 512, (0, 0, 0))
    assert scene.camera.up == (0, 0, 1)
    assert scene.camera.fov_y == 40 and scene.camera.near == 0.01
    ambient, headlight = scene.lights
    assert ambient == Light(kind="ambient", color=(1, 1, 1), intensity=0.1)
    assert headlight.kind == "distant" and headlight.intensity == 1 and headlight.color == (1, 1, 1)
    assert headlight.to_light == pytest.approx((0, -1, 0))  # from look_at towards the eye
    assert scene.materials == (DEFAULT_MATERIAL,)
    assert DEFAULT_MATERIAL.name == "default" and DEFAULT_MATERIAL.color == (0.8, 0.8, 0.8)
    assert (DEFAULT_MATERIAL.ka, DEFAULT_MATERIAL.kd, DEFAULT_MATERIAL.ks) == (1, 1, 0)
    assert scene.objects[0].material == 0


def test_material_defaults_and_order(scene_dir: Path) -> None:
    data = base_scene(
        materials={"b": {}, "a": {"color": [1, 0, 0]}},
        objects=[{"patches": [FLAT_PATCH]}, {"patches": [FLAT_PATCH], "material": "a"}],
    )
    scene = load_scene(write_scene(scene_dir, data))
    assert [m.name for m in scene.materials] == ["b", "a", "default"]  # definition order, then default
    b = scene.materials[0]
    assert (b.color, b.ka, b.kd, b.ks, b.specular_color, b.exponent) == ((0.8, 0.8, 0.8), 1, 1, 0, (1, 1, 1), 20)
    assert scene.patch_material.tolist() == [2, 1]


def test_a_defined_default_material_replaces_the_builtin(scene_dir: Path) -> None:
    data = base_scene(materials={"default": {"color": [0, 1, 0]}}, objects=[{"patches": [FLAT_PATCH]}])
    scene = load_scene(write_scene(scene_dir, data))
    assert [m.color for m in scene.materials] == [(0, 1, 0)]
    assert scene.patch_material.tolist() == [0]


def test_explicit_empty_lights_means_no_lights() -> None:
    assert scene_from_dict(base_scene(lights=[])).lights == ()


def test_empty_objects_list() -> None:
    scene = scene_from_dict(base_scene())
    assert scene.path is None
    assert scene.patches.shape == (0, 4, 4, 3)
    assert scene.patch_material.shape == (0,) and scene.patch_material.dtype == np.int32
    assert scene.objects == () and scene.materials == ()


def test_scene_from_dict_base_dir(tmp_path: Path) -> None:
    (tmp_path / "one.bpt").write_text(bpt_text([flat_points()]))
    scene = scene_from_dict(base_scene(objects=[{"bpt": "one.bpt"}]), base_dir=str(tmp_path))
    assert scene.patches.shape == (1, 4, 4, 3)


# ---------------------------------------------------------------------------------------------
# Transforms


def transformed(point: list[float], transform: dict) -> np.ndarray:
    """Where `transform` puts `point`, read back from a patch whose corner is `point`."""
    patch = copy.deepcopy(FLAT_PATCH)
    patch[0][0] = point
    scene = scene_from_dict(base_scene(objects=[{"patches": [patch], "transform": transform}]))
    return scene.patches[0, 0, 0]


def test_rotate_90_about_z_maps_x_to_y() -> None:
    np.testing.assert_allclose(transformed([1, 0, 0], {"rotate": [90, 0, 0, 1]}), [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(transformed([0, 1, 0], {"rotate": [90, 0, 0, 5]}), [-1, 0, 0], atol=1e-15)


def test_scale_then_rotate_then_translate() -> None:
    # Uniform scale 2: (1,0,0) -> (2,0,0); 90 degrees about z -> (0,2,0); translate -> (1,4,3).
    result = transformed([1, 0, 0], {"translate": [1, 2, 3], "rotate": [90, 0, 0, 1], "scale": 2})
    np.testing.assert_allclose(result, [1, 4, 3], atol=1e-12)
    # Per-axis scale: (1,2,3) -> (1,4,9); 120 degrees about (1,1,1) sends x->y->z->x, so
    # (1,4,9) -> (9,1,4); translate (10,0,0) -> (19,1,4).
    result = transformed([1, 2, 3], {"scale": [1, 2, 3], "rotate": [120, 1, 1, 1], "translate": [10, 0, 0]})
    np.testing.assert_allclose(result, [19, 1, 4], atol=1e-12)


def test_rotation_by_an_arbitrary_angle() -> None:
    angle = 30.0
    result = transformed([1, 0, 0], {"rotate": [angle, 0, 0, 1]})
    c, s = math.cos(math.radians(angle)), math.sin(math.radians(angle))
    np.testing.assert_allclose(result, [c, s, 0], atol=1e-15)
    # Right-handed about x: y goes to z.
    np.testing.assert_allclose(transformed([0, 1, 0], {"rotate": [90, 1, 0, 0]}), [0, 0, 1], atol=1e-15)


def test_matrix_transform() -> None:
    matrix = [[0, -1, 0, 5], [1, 0, 0, 6], [0, 0, 2, 7], [0, 0, 0, 1]]
    np.testing.assert_allclose(transformed([1, 2, 3], {"matrix": matrix}), [3, 7, 13])


def test_transform_applies_to_bpt_patches(scene_dir: Path) -> None:
    (scene_dir / "one.bpt").write_text(bpt_text([flat_points()]))
    data = base_scene(objects=[{"bpt": "one.bpt", "transform": {"translate": [0, 0, 2]}}])
    scene = load_scene(write_scene(scene_dir, data))
    assert np.all(scene.patches[..., 2] == 2)


# ---------------------------------------------------------------------------------------------
# Warnings


def test_unknown_keys_warn_and_are_recorded(scene_dir: Path) -> None:
    data = base_scene(
        extra=1,
        objects=[{"patches": [FLAT_PATCH], "colour": [1, 0, 0]}],
        lights=[{"type": "ambient", "position": [0, 0, 1]}],
        materials={"m": {"shine": 3}},
    )
    data["camera"]["zoom"] = 2
    path = write_scene(scene_dir, data)
    with pytest.warns(SceneWarning) as record:
        scene = load_scene(path)
    expected = (
        "scenes/x.json: extra: unknown key (ignored)",
        "scenes/x.json: camera.zoom: unknown key (ignored)",
        "scenes/x.json: materials.m.shine: unknown key (ignored)",
        "scenes/x.json: lights[0].position: unknown key (ignored)",
        "scenes/x.json: objects[0].colour: unknown key (ignored)",
    )
    assert sorted(scene.warnings) == sorted(expected)
    assert sorted(str(w.message) for w in record) == sorted(expected)


# ---------------------------------------------------------------------------------------------
# Errors with exact messages


def _with(path: str, value: Any, base: dict | None = None) -> dict:
    """`base` (default: a scene with one inline object) with the value at dotted `path` set."""
    scene = copy.deepcopy(base if base is not None else base_scene(objects=[{"patches": [FLAT_PATCH]}]))
    keys = path.split(".")
    target: Any = scene
    for key in keys[:-1]:
        target = target[int(key)] if isinstance(target, list) else target.setdefault(key, {})
    last = keys[-1]
    if isinstance(target, list):
        target[int(last)] = value
    else:
        target[last] = value
    return scene


THREE_OBJECTS = base_scene(objects=[{"patches": []}, {"patches": []}, {"patches": [FLAT_PATCH]}])
WITH_GLAZE = base_scene(materials={"glaze": {}}, objects=[{"patches": [FLAT_PATCH]}])
FIVE_PATCHES = base_scene(objects=[{"patches": []}, {"patches": [FLAT_PATCH] * 5}])
NAN_PATCH = copy.deepcopy(FLAT_PATCH)
NAN_PATCH[2][1] = [0, float("nan"), 0]

SCENE_ERRORS: list[tuple[dict, str]] = [
    (_with("objects.2.transform", {"scale": [1, 2]}, THREE_OBJECTS),
     "objects[2].transform.scale: expected 3 numbers, got 2"),
    (_with("camera.fov_y", "wide"), 'camera.fov_y: expected a number in (0, 180), got "wide"'),
    (_with("camera.fov_y", 180), "camera.fov_y: expected a number in (0, 180), got 180"),
    (_with("camera.fov_y", 0.0), "camera.fov_y: expected a number in (0, 180), got 0.0"),
    (_with("camera.fov_y", True), "camera.fov_y: expected a number in (0, 180), got true"),
    (_with("camera.near", 0), "camera.near: expected a number > 0, got 0"),
    (_with("camera.near", -1.5), "camera.near: expected a number > 0, got -1.5"),
    (_with("camera.eye", [0, 0, 0]), "camera.look_at: must differ from camera.eye, both are [0.0, 0.0, 0.0]"),
    (_with("camera.up", [0, 3, 0]), "camera.up: must not be parallel to the view direction (look_at - eye)"),
    (_with("camera.up", [0, 0, 0]), "camera.up: must be a non-zero vector"),
    (_with("camera.eye", [0, "a", 0]), 'camera.eye[1]: expected a finite number, got "a"'),
    (_with("camera.eye", [0, float("inf"), 0]), "camera.eye[1]: expected a finite number, got Infinity"),
    (_with("camera.look_at", None), "camera.look_at: expected a list of 3 numbers, got null"),
    (base_scene(camera={"eye": [0, 1, 0]}), "camera.look_at: required key is missing"),
    ({"objects": []}, "camera: required key is missing"),
    ({"camera": {"eye": [0, -1, 0], "look_at": [0, 0, 0]}},
     "objects: required key is missing (use [] for an empty scene)"),
    (_with("objects.0.material", "gold", WITH_GLAZE), "objects[0].material: unknown material 'gold' (known: glaze)"),
    (_with("objects.0.material", "gold"), "objects[0].material: unknown material 'gold' (known: none)"),
    (_with("objects.1.patches.4", NAN_PATCH, FIVE_PATCHES), "objects[1].patches[4]: control point [2][1] is not finite"),
    (_with("objects.1.patches.0", FLAT_PATCH[:3], FIVE_PATCHES),
     "objects[1].patches[0]: expected 4 rows of 4 control points, got 3 rows"),
    (_with("objects.0.patches.0.1", [[0, 0, 0]] * 5), "objects[0].patches[0][1]: expected 4 control points, got 5"),
    (_with("objects.0.patches.0.1.2", [0, 0]), "objects[0].patches[0][1][2]: expected 3 numbers, got 2"),
    (_with("objects.0.patches.0.1.2", [0, None, 0]), "objects[0].patches[0][1][2][1]: expected a number, got null"),
    (_with("objects.0.patches", {"a": 1}), 'objects[0].patches: expected a list of patches, got {"a": 1}'),
    (_with("objects.0.bpt", "x.bpt"), 'objects[0]: has \'bpt\' and \'patches\'; give exactly one of "bpt", "patches" and "mesh"'),
    (base_scene(objects=[{"name": "n"}]),
     'objects[0]: needs one of "bpt" (a .bpt file), "patches" (inline control points) or "mesh" (a control mesh)'),
    (_with("objects.0.name", 7), "objects[0].name: expected a string, got 7"),
    (_with("objects.0.transform", {"matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]}),
     "objects[0].transform.matrix: only affine transforms are supported (the last row must be [0, 0, 0, 1])"),
    (_with("objects.0.transform", {"matrix": [[1, 0, 0, 0]] * 3}),
     "objects[0].transform.matrix: expected 4 rows of 4 numbers, got 3 rows"),
    (_with("objects.0.transform", {"matrix": [[1, 0, 0]] * 4}),
     "objects[0].transform.matrix[0]: expected 4 numbers, got 3"),
    (_with("objects.0.transform", {"matrix": [[0, 0, 0, 0]] * 3 + [[0, 0, 0, 1]]}),
     "objects[0].transform.matrix: the matrix is singular (it would flatten the object)"),
    (_with("objects.0.transform", {"matrix": np.eye(4).tolist(), "scale": 2, "translate": [0, 0, 0]}),
     'objects[0].transform: "matrix" cannot be combined with scale, translate'),
    (_with("objects.0.transform", {"scale": 0}), "objects[0].transform.scale: scale factors must be non-zero, got 0"),
    (_with("objects.0.transform", {"scale": [1, 0.0, 1]}),
     "objects[0].transform.scale: scale factors must be non-zero, got [1, 0.0, 1]"),
    (_with("objects.0.transform", {"scale": "big"}),
     'objects[0].transform.scale: expected a number or 3 numbers, got "big"'),
    (_with("objects.0.transform", {"rotate": [90, 0, 0, 0]}),
     "objects[0].transform.rotate: the rotation axis must be non-zero"),
    (_with("objects.0.transform", {"rotate": [90, 0, 1]}),
     "objects[0].transform.rotate: expected 4 numbers [angle_degrees, ax, ay, az], got 3"),
    (_with("objects.0.transform", {"translate": 5}),
     "objects[0].transform.translate: expected a list of 3 numbers, got 5"),
    (base_scene(lights=[{"type": "area"}]), 'lights[0].type: unknown light type "area" (allowed: ambient, distant, point, spot)'),
    (base_scene(lights=[{"color": [1, 1, 1]}]),
     "lights[0].type: required key is missing (one of ambient, distant, point, spot)"),
    (base_scene(lights=[{"type": "distant"}]), "lights[0].to_light: required key is missing"),
    (base_scene(lights=[{"type": "distant", "to_light": [0, 0, 0]}]), "lights[0].to_light: must be a non-zero vector"),
    (base_scene(lights=[{"type": "point"}]), "lights[0].position: required key is missing"),
    (base_scene(lights=[{"type": "ambient", "color": [1, -1, 1]}]),
     "lights[0].color[1]: expected a number >= 0, got -1"),
    (base_scene(lights=[{"type": "ambient", "intensity": -0.5}]),
     "lights[0].intensity: expected a number >= 0, got -0.5"),
    (base_scene(lights={"type": "ambient"}), 'lights: expected a list of lights, got {"type": "ambient"}'),
    (base_scene(image={"width": 512.0}), "image.width: expected an integer >= 1, got 512.0"),
    (base_scene(image={"height": True}), "image.height: expected an integer >= 1, got true"),
    (base_scene(image={"height": 0}), "image.height: expected an integer >= 1, got 0"),
    (base_scene(image={"background": [0, 0]}), "image.background: expected 3 numbers, got 2"),
    (base_scene(materials={"m": {"exponent": 0}}), "materials.m.exponent: expected a number > 0, got 0"),
    (base_scene(materials={"a b": {"kd": "x"}}), 'materials["a b"].kd: expected a number >= 0, got "x"'),
    (base_scene(materials=[]), "materials: expected an object mapping names to materials, got []"),
    (base_scene(objects=[{"bpt": ""}]), "objects[0].bpt: expected a file name, got an empty string"),
]


@pytest.mark.parametrize("data, expected", SCENE_ERRORS, ids=[e for _, e in SCENE_ERRORS])
def test_scene_error_messages(scene_dir: Path, data: dict, expected: str) -> None:
    assert error_of(scene_dir, data) == f"scenes/x.json: {expected}"


def test_dict_input_is_named_scene() -> None:
    with pytest.raises(SceneError) as info:
        scene_from_dict(_with("camera.fov_y", "wide"))
    assert str(info.value) == '<scene>: camera.fov_y: expected a number in (0, 180), got "wide"'
    with pytest.raises(SceneError) as info:
        scene_from_dict([1, 2])  # type: ignore[arg-type]
    assert str(info.value) == "<scene>: expected a JSON object at the top level, got [1, 2]"


def test_invalid_json(scene_dir: Path) -> None:
    (scene_dir / "x.json").write_text('{\n  "camera": {"eye": [0, 1, 2]}\n  "objects": []\n}')
    with pytest.raises(SceneError) as info:
        load_scene("scenes/x.json")
    assert str(info.value) == "scenes/x.json:3:3: invalid JSON: Expecting ',' delimiter"


def test_missing_scene_file(scene_dir: Path) -> None:
    with pytest.raises(SceneError) as info:
        load_scene("scenes/x.json")
    assert str(info.value) == "scenes/x.json: cannot read: [Errno 2] No such file or directory"


def test_scene_error_is_a_value_error() -> None:
    assert issubclass(SceneError, ValueError)
    assert issubclass(SceneWarning, UserWarning)


# ---------------------------------------------------------------------------------------------
# Malformed input never escapes as anything but SceneError

MALFORMED: list[Any] = [
    None, [], "scene", 3, {"camera": None, "objects": []}, {"camera": [], "objects": []},
    {"camera": {"eye": [0, 0], "look_at": [0, 0, 1]}, "objects": []},
    {"camera": {"eye": [[0], 0, 0], "look_at": [0, 0, 1]}, "objects": []},
    {"camera": {"eye": "000", "look_at": [0, 0, 1]}, "objects": []},
    {"camera": {"eye": [0, 0, 10 ** 400], "look_at": [0, 0, 1]}, "objects": []},
    base_scene(objects=None), base_scene(objects={}), base_scene(objects=[None]), base_scene(objects=[[]]),
    base_scene(objects=[{"patches": None}]), base_scene(objects=[{"patches": [None]}]),
    base_scene(objects=[{"patches": [[None] * 4]}]), base_scene(objects=[{"patches": [[[None] * 4] * 4]}]),
    base_scene(objects=[{"patches": [[[[0, 0, "z"]] * 4] * 4]}]),
    base_scene(objects=[{"patches": [[[[0, 0, [0]]] * 4] * 4]}]),
    base_scene(objects=[{"patches": [[[[0, 0, 0, 0]] * 4] * 4]}]),
    base_scene(objects=[{"patches": "patches"}]), base_scene(objects=[{"patches": [1, 2]}]),
    base_scene(objects=[{"patches": [[[0, 0, 0]] * 16]}]),  # a flat list of 16 points
    base_scene(objects=[{"bpt": None}]), base_scene(objects=[{"bpt": ["a"]}]),
    base_scene(objects=[{"bpt": "missing.bpt"}]),
    base_scene(objects=[{"patches": [], "material": None}]), base_scene(objects=[{"patches": [], "material": {}}]),
    base_scene(objects=[{"patches": [], "transform": None}]), base_scene(objects=[{"patches": [], "transform": []}]),
    base_scene(objects=[{"patches": [], "transform": {"matrix": None}}]),
    base_scene(objects=[{"patches": [], "transform": {"matrix": [[None] * 4] * 4}}]),
    base_scene(objects=[{"patches": [], "transform": {"matrix": [1] * 16}}]),
    base_scene(objects=[{"patches": [], "transform": {"rotate": None}}]),
    base_scene(objects=[{"patches": [], "transform": {"rotate": ["90", 0, 0, 1]}}]),
    base_scene(objects=[{"patches": [], "transform": {"scale": [None, 1, 1]}}]),
    base_scene(objects=[{"patches": [], "transform": {"scale": float("nan")}}]),
    base_scene(lights=None), base_scene(lights=[None]), base_scene(lights=[[]]), base_scene(lights=["ambient"]),
    base_scene(lights=[{"type": None}]), base_scene(lights=[{"type": ["point"]}]),
    base_scene(lights=[{"type": "point", "position": None}]),
    base_scene(lights=[{"type": "distant", "to_light": [0, 0, float("nan")]}]),
    base_scene(image=None), base_scene(image=[]), base_scene(image={"width": "512"}),
    base_scene(image={"width": -3}), base_scene(image={"background": None}),
    base_scene(materials=None), base_scene(materials={"m": None}), base_scene(materials={"m": []}),
    base_scene(materials={"m": {"color": "red"}}), base_scene(materials={1: {}}),
    base_scene(materials={"m": {"ka": float("inf")}}),
]


@pytest.mark.parametrize("data", MALFORMED, ids=[f"malformed{i}" for i in range(len(MALFORMED))])
def test_malformed_input_raises_scene_error(data: Any) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SceneWarning)
        with pytest.raises(SceneError):
            scene_from_dict(data)


FUZZ_VALUES: list[Any] = [None, True, "x", 0, -1, 1.5, float("nan"), [], [[]], [1, 2, 3], {}, {"a": None}]


def _paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    """Every path to a node (dict key or list index) inside a JSON tree."""
    found = [prefix] if prefix else []
    children = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for key, child in children:
        found.extend(_paths(child, prefix + (key,)))
    return found


def _replaced(tree: Any, path: tuple, value: Any) -> Any:
    tree = copy.deepcopy(tree)
    target = tree
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return tree


def test_fuzz_every_node_with_wrong_types() -> None:
    """Replace each node of a rich valid scene by values of the wrong type; only SceneError may escape."""
    valid = base_scene(
        image={"width": 8, "height": 8, "background": [0, 0, 0]},
        lights=[{"type": "ambient"}, {"type": "distant", "to_light": [0, 0, 1]}, {"type": "point", "position": [1, 2, 3]}],
        materials={"m": {"color": [1, 1, 1], "ka": 1, "kd": 1, "ks": 1, "specular_color": [1, 1, 1], "exponent": 5}},
        objects=[
            {"name": "a", "patches": [FLAT_PATCH], "material": "m",
             "transform": {"scale": [1, 2, 3], "rotate": [10, 0, 0, 1], "translate": [1, 2, 3]}},
            {"patches": [FLAT_PATCH], "transform": {"matrix": np.eye(4).tolist()}},
        ],
    )
    assert isinstance(scene_from_dict(valid), Scene)
    outcomes = {"ok": 0, "error": 0}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SceneWarning)
        for path in _paths(valid):
            for value in FUZZ_VALUES:
                try:
                    scene_from_dict(_replaced(valid, path, value))
                    outcomes["ok"] += 1
                except SceneError:
                    outcomes["error"] += 1
    assert outcomes["error"] > 0

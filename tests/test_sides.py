"""One-sided objects (`"sides": 1`, RIB `Sides 1`): samples on the side an object does not show are
not written, on every path (owned and atomic leaf writes, with and without refinement, Catmull's
area averaging), against the float64 ray cast that culls alike; and the RIB orientation rules."""
import warnings

import numpy as np
import pytest

import patchcl
import patchcl.truth as truth
from patchcl.rib import read_rib
from conftest import TEAPOT, boundary, flat_patch, scene_dict

FACING = flat_patch([(-1, -1, -3), (1, -1, -3), (-1, 1, -3), (1, 1, -3)])  # dP/du x dP/dv = +z: towards the eye


@pytest.mark.parametrize("opts", [dict(leaf_writes="owned"), dict(leaf_writes="atomic"),
                                  pytest.param(dict(leaf_writes="owned", refine=False), marks=pytest.mark.slow),
                                  pytest.param(dict(leaf_writes="atomic", refine=False), marks=pytest.mark.slow),
                                  pytest.param(dict(aa="area"), marks=pytest.mark.slow), dict(samples=2)])
@pytest.mark.parametrize("orientation, seen", [("normal", True), ("reverse", False)])
def test_a_facing_patch_shows_only_its_front(opts, orientation, seen):
    d = scene_dict([FACING], width=16, height=16)
    d["objects"][0].update(sides=1, orientation=orientation)
    r = patchcl.render(patchcl.scene_from_dict(d), patchcl.RenderOptions(**opts))
    two = patchcl.render(patchcl.scene_from_dict(scene_dict([FACING], width=16, height=16)), patchcl.RenderOptions(**opts))
    assert two.alpha.sum() > 20
    np.testing.assert_array_equal(r.alpha, two.alpha if seen else 0 * two.alpha)


@pytest.mark.parametrize("orientation", ["normal", pytest.param("reverse", marks=pytest.mark.slow)])
def test_one_sided_teapot_against_the_culling_truth(teapot, orientation):
    """Newell's teapot's normals point inward: `normal` shows the insides of its far walls (and of
    the spout and handle), `reverse` its outside. Coverage differs from the float64 ray cast with the
    same culling only on the boundary of the true set, and the same patch wins inside it."""
    import dataclasses
    scene = dataclasses.replace(teapot, patch_cull=np.full(len(teapot.patches), 1 if orientation == "normal" else -1,
                                                           np.int8))
    r = patchcl.render(scene, patchcl.RenderOptions(width=64, height=64, aovs=("uv",)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        t = truth.cast(scene, 64, 64)
    hit = r.alpha == 1
    assert t.hit.sum() > 300
    assert boundary(t.hit)[hit ^ t.hit].all()
    inner = hit & t.hit & ~boundary(t.hit)
    assert (r.patch[inner] == t.patch[inner]).mean() >= 0.98
    both = patchcl.render(teapot, patchcl.RenderOptions(width=64, height=64, aovs=("uv",)))
    if orientation == "reverse":   # the outside: the same picture as two-sided, where the outside is seen
        assert (both.patch[inner] == r.patch[inner]).mean() >= 0.98
    else:
        assert (both.patch[inner] == r.patch[inner]).mean() < 0.5


def test_sides_keys_are_checked():
    d = scene_dict([FACING])
    d["objects"][0]["sides"] = 3
    with pytest.raises(patchcl.SceneError, match=r"objects\[0\].sides: expected 1"):
        patchcl.scene_from_dict(d)
    d["objects"][0].update(sides=1, orientation="inward")
    with pytest.raises(patchcl.SceneError, match=r"objects\[0\].orientation: unknown orientation"):
        patchcl.scene_from_dict(d)


RIB = 'Format 16 16 1\nProjection "perspective" "fov" 60\nWorldBegin\n{}\nPatch "bilinear" "P" [-1 -1 5  1 -1 5  -1 1 5  1 1 5]\nWorldEnd\n'


@pytest.mark.parametrize("attrs, seen", [
    ("Sides 1", False),                                   # left-handed: counter-clockwise on screen is the back
    ("Sides 1\nReverseOrientation", True),
    ('Sides 1\nOrientation "rh"', True),
    ('Sides 1\nOrientation "inside"', True),
    ("Sides 1\nScale 1 1 -1\nTranslate 0 0 -10", True),   # a right-handed object space: its outside turns
    ("Sides 1\nScale 1 1 -1\nTranslate 0 0 -10\nReverseOrientation", False),
    ("Sides 2", True)])
def test_rib_orientation_and_sides(tmp_path, attrs, seen):
    """RenderMan's rule: with a left-handed orientation a patch whose corners run clockwise on screen
    faces the camera (the RI spec's polygons), right-handed counter-clockwise; `outside` takes the
    handedness of the object's space."""
    (tmp_path / "a.rib").write_text(RIB.format(attrs))
    (frame,) = read_rib(tmp_path / "a.rib")
    r = patchcl.render(frame.scene, patchcl.RenderOptions())
    assert (r.alpha.sum() > 20) == seen

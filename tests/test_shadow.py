"""Spot lights (RenderMan's spotlight) and their shadow maps (a depth render from the light,
percentage-closer filtered): the device's colour against the float64 reference's falloff, the
shadow's outline against the truth's exact shadow rays, maps written and read back, and the keys'
errors."""
import dataclasses
import warnings

import numpy as np
import pytest

import patchcl
import patchcl.truth as truth
from patchcl.device import kernel_defines
from patchcl.shadow import make_map, read_map, write_map
from conftest import _ring, boundary, flat_patch

FLOOR = flat_patch([(-4, -4, 0), (4, -4, 0), (-4, 4, 0), (4, 4, 0)])
CARD = flat_patch([(-0.7, -0.7, 1.2), (0.7, -0.7, 1.2), (-0.7, 0.7, 1.2), (0.7, 0.7, 1.2)])


def spot_scene(shadow=None, size=64, cone=35.0, delta=8.0, beam=2.0, patches=(FLOOR, CARD)):
    light = {"type": "spot", "position": [0.5, 0.3, 4], "look_at": [0, 0, 0], "intensity": 16, "cone_angle": cone,
             "cone_delta": delta, "beam_distribution": beam}
    if shadow is not None:
        light["shadow"] = shadow
    return patchcl.scene_from_dict({
        "image": {"width": size, "height": size},
        "camera": {"eye": [0, -7, 6], "look_at": [0, 0, 0], "up": [0, 0, 1], "fov_y": 45},
        "lights": [light], "materials": {"m": {"color": [0.8, 0.8, 0.8], "ka": 0, "kd": 1, "ks": 0.3, "exponent": 20}},
        "objects": [{"patches": [np.asarray(p).tolist() for p in patches], "material": "m"}]})


_TRUTH = {}


def _truth(scene, size, key=None):
    """The truth of scene at size x size; with a key, cast once (its colour takes exact shadow rays,
    whatever the map's resolution)."""
    if key is None or (key, size) not in _TRUTH:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            t = truth.cast(scene, size, size)
        if key is None:
            return t
        _TRUTH[key, size] = t
    return _TRUTH[key, size]


@pytest.mark.parametrize("cone, delta, beam", [(35.0, 8.0, 2.0), (20.0, 0.0, 0.0), (50.0, 50.0, 6.0)])
def test_spot_falloff_against_the_reference(cone, delta, beam):
    """Unshadowed: the colour is the float64 reference's (cone, its fading edge, the beam's falloff,
    specular) to 1e-4 of the brightest, where both see the same patch away from its edges."""
    scene = spot_scene(cone=cone, delta=delta, beam=beam, patches=(FLOOR,))
    r = patchcl.render(scene, patchcl.RenderOptions(width=64, height=64))
    t = _truth(scene, 64)
    inner = (r.alpha == 1) & t.hit & ~boundary(t.hit)
    assert t.color[inner].max() > 0.1
    assert np.abs(r.color[inner] - t.color[inner]).max() <= 1e-4 * t.color.max() + 1e-6


@pytest.mark.parametrize("resolution", [128, pytest.param(512, marks=pytest.mark.slow)])
def test_shadow_outline_matches_the_shadow_rays(resolution):
    """A card over a floor under a shadowed spot: the pixels in shadow (black: no ambient light)
    are the truth's, whose colour takes a shadow ray per sample, but within a pixel and the map's
    texel (projected onto the floor) of the truth's outline, at most 3% of the shadow's pixels."""
    scene = spot_scene(shadow={"resolution": resolution, "bias": 0.01, "samples": 1})
    r = patchcl.render(scene, patchcl.RenderOptions(width=96, height=96, aovs=("uv",)))
    t = _truth(scene, 96, key="card")
    floor = (r.patch == 0) & (t.patch == 0)   # the card's own silhouette is coverage, not shadow
    dark_r = floor & (r.color.max(-1) < 1e-3)
    dark_t = floor & (t.color.max(-1) < 1e-3)
    assert dark_t.sum() > 500
    mismatch = dark_r ^ dark_t
    near_outline = boundary(dark_t)
    if resolution < 256:   # a texel of the 128 map spans about a pixel of this view: a ring wider
        near_outline = _ring(near_outline)
    assert near_outline[mismatch].all(), np.argwhere(mismatch & ~near_outline)[:5].tolist()
    assert mismatch.sum() <= 0.03 * dark_t.sum()


def test_a_written_map_gives_the_same_frame(tmp_path):
    """A map made by the renderer, written (one Z channel and its projection) and named by
    "shadow": {"map": ...}: its depths back bit for bit, its projection to float32 (the file's
    attribute), and the frame the generated map gives to 1e-6."""
    made = spot_scene(shadow={"resolution": 64, "bias": 0.02, "samples": 3, "blur": 0.01})
    smap = make_map(patchcl.Renderer(), made, made.lights[0], patchcl.RenderOptions())
    write_map(tmp_path / "card.exr", smap)
    back = read_map(tmp_path / "card.exr")
    np.testing.assert_array_equal(back.z, smap.z)
    np.testing.assert_allclose(back.raster_from_world, smap.raster_from_world, rtol=1e-7)
    read = spot_scene(shadow={"map": str(tmp_path / "card.exr"), "bias": 0.02, "samples": 3, "blur": 0.01})
    a = patchcl.render(made, patchcl.RenderOptions())
    b = patchcl.render(read, patchcl.RenderOptions())
    np.testing.assert_allclose(b.color, a.color, rtol=0, atol=1e-6)


def test_shadow_and_spot_code_only_where_used(teapot):
    opts = patchcl.RenderOptions()
    d = kernel_defines(teapot, opts, atomic64=True)
    assert d["N_SPOT"] == 0 and not d["SHADOWS"]
    d = kernel_defines(spot_scene(), opts, atomic64=True)
    assert d["N_SPOT"] == 1 and not d["SHADOWS"]
    d = kernel_defines(spot_scene(shadow={}), opts, atomic64=True)
    assert d["N_SPOT"] == 1 and d["SHADOWS"]


@pytest.mark.parametrize("light, message", [
    ({"cone_angle": 95}, "lights[0].cone_angle: expected a number in (0, 89]"),
    ({"look_at": [0.5, 0.3, 4]}, "lights[0].look_at: must differ from position"),
    ({"shadow": {"resolution": 0}}, "lights[0].shadow.resolution"),
    ({"shadow": {"samples": 40}}, "lights[0].shadow.samples: at most 16"),
    ({"shadow": {"map": "no-such.exr"}}, "lights[0].shadow.map: no such file"),
])
def test_spot_keys_are_checked(light, message):
    d = {"camera": {"eye": [0, -7, 6], "look_at": [0, 0, 0], "up": [0, 0, 1]},
         "lights": [{"type": "spot", "position": [0.5, 0.3, 4], "look_at": [0, 0, 0], **light}], "objects": []}
    with pytest.raises(patchcl.SceneError) as e:
        patchcl.scene_from_dict(d)
    assert message in str(e.value)


def test_a_file_that_is_no_map_is_a_clear_error(tmp_path):
    import OpenImageIO as oiio
    oiio.ImageBuf(np.zeros((4, 4, 3), np.float32)).write(str(tmp_path / "rgb.exr"))
    scene = spot_scene(shadow={"map": str(tmp_path / "rgb.exr")})
    with pytest.raises(ValueError, match="rgb.exr: not a shadow map"):
        patchcl.render(scene, patchcl.RenderOptions(width=8, height=8))

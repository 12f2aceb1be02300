"""RIB input (host/rib.py): small RIB files against their equivalent JSON scenes, bit for bit;
errors with file and line; truncated and mutated files give errors or images, never a traceback;
the public RIB files of ../shared/data/rib render."""
import warnings
from pathlib import Path

import numpy as np
import pytest

import patchcl
from patchcl.rib import RibError, RibWarning, read_rib
from conftest import ROOT

SHARED_RIB = ROOT.parent / "shared" / "data" / "rib"
FLIP = np.diag([1.0, 1.0, -1.0, 1.0])

PATCH = " ".join(f"{x} {y} {0.3 * ((x * y) % 2)}" for y in (-1, -0.3, 0.3, 1) for x in (-1, -0.3, 0.3, 1))
RIB = f"""# a test scene
Format 48 36 1
Projection "perspective" "fov" [40]
Clipping 0.5 100
PixelSamples 2 2
PixelFilter "gaussian" 2 2
Translate 0 0 6
Rotate 20 1 0 0
WorldBegin
  LightSource "ambientlight" 1 "intensity" [0.2]
  LightSource "distantlight" 2 "intensity" 0.9 "from" [0 0 -1] "to" [0 0 0]
  AttributeBegin
    Color [1 0.5 0.25]
    Surface "plastic" "Ks" [0.4] "roughness" [0.05]
    Translate -1.2 0 0
    Basis "b-spline" 1 "catmull-rom" 1
    Patch "bicubic" "P" [{PATCH}]
  AttributeEnd
  ObjectBegin 7
    Scale 0.5 0.5 0.5
    PatchMesh "bilinear" 2 "nonperiodic" 3 "nonperiodic" "P" [0 0 0  1 0 0  0 1 0  1 1 0  0 2 0.5  1 2 0.5]
  ObjectEnd
  TransformBegin
    Translate 1 -0.5 0
    ObjectInstance 7
  TransformEnd
  ReadArchive "part.rib"
WorldEnd
"""
PART = 'Surface "matte"\nTranslate 0 0 -1\nPatch "bilinear" "P" [-3 -3 0  3 -3 0  -3 3 0  3 3 0]\n'


def _rotx(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    m = np.eye(4)
    m[1:3, 1:3] = [[c, -s], [s, c]]
    return m


def _tr(x, y, z):
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


def _equivalent_json():
    """The scene RIB describes, written by hand in the JSON form (docs/scene-format.md, "RIB input")."""
    cam = _tr(0, 0, 6) @ _rotx(20)
    to = lambda m: (FLIP @ cam @ m).tolist()
    pts = np.array(PATCH.split(), dtype=float).reshape(4, 4, 3).transpose(1, 0, 2)
    from patchcl.bases import BASES
    plastic = {"color": [1, 0.5, 0.25], "ka": 1.0, "kd": 0.5, "ks": 0.4, "exponent": 1 / 0.05,
               "specular_color": [1, 1, 1]}
    matte = {"color": [1, 1, 1], "ka": 1.0, "kd": 1.0, "ks": 0.0}
    mesh = np.array([0, 0, 0, 1, 0, 0, 0, 1, 0, 1, 1, 0, 0, 2, 0.5, 1, 2, 0.5], dtype=float).reshape(3, 2, 3)
    return {
        "image": {"width": 48, "height": 36, "samples": 2, "filter": "gaussian", "filter_width": 2},
        "camera": {"eye": [0, 0, 0], "look_at": [0, 0, -1], "up": [0, 1, 0], "fov_y": 40, "near": 0.5},
        "lights": [{"type": "ambient", "color": [1, 1, 1], "intensity": 0.2},
                   {"type": "distant", "color": [1, 1, 1], "intensity": 0.9,
                    "to_light": (FLIP @ cam)[:3, :3].dot([0, 0, -1]).tolist()}],
        "materials": {"p": plastic, "m": matte},
        "objects": [
            {"patches": [pts.tolist()], "material": "p", "transform": {"matrix": to(_tr(-1.2, 0, 0))},
             "basis": [{"matrix": BASES["b-spline"][0].tolist(), "step": 1},
                       {"matrix": BASES["catmull-rom"][0].tolist(), "step": 1}]},
            {"mesh": mesh.transpose(1, 0, 2).tolist(), "type": "bilinear", "material": "m",
             "transform": {"matrix": to(_tr(1, -0.5, 0) @ np.diag([0.5, 0.5, 0.5, 1]))}},
            {"patches": [np.array([[[-3, -3, 0], [-3, 3, 0]], [[3, -3, 0], [3, 3, 0]]]).tolist()], "type": "bilinear",
             "material": "m", "transform": {"matrix": to(_tr(0, 0, -1))}},
        ]}


@pytest.fixture()
def rib_dir(tmp_path):
    (tmp_path / "scene.rib").write_text(RIB)
    (tmp_path / "part.rib").write_text(PART)
    return tmp_path


def test_rib_gives_the_equivalent_json_scenes_image_bit_for_bit(rib_dir):
    """Transforms, attribute and transform scoping, Basis, Patch, a bilinear PatchMesh in an
    instanced object, an archive, lights, PixelSamples and PixelFilter."""
    (frame,) = read_rib(rib_dir / "scene.rib")
    want = patchcl.scene_from_dict(_equivalent_json())
    np.testing.assert_array_equal(frame.scene.patches, want.patches)
    a = patchcl.render(frame.scene, patchcl.RenderOptions())
    b = patchcl.render(want, patchcl.RenderOptions())
    assert a.alpha.mean() > 0.3
    for name in ("color", "alpha", "z"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.mark.parametrize("text, message", [
    ("WorldBegin\nAttributeBegin\nWorldEnd\n", "scene.rib:3: WorldEnd without WorldBegin; AttributeBegin at line 2 is open"),
    ("WorldBegin\nAttributeEnd\n", "scene.rib:2: AttributeEnd without AttributeBegin"),
    ("WorldBegin\n", "scene.rib: WorldBegin at 1 has no WorldEnd"),
    ("WorldBegin\nTranslate 1 2\nWorldEnd\n", "scene.rib:2: expected 3 numbers, got 2"),
    ("WorldBegin\nFoo 1 2 3\nWorldEnd\n", "scene.rib:2: unknown request 'Foo'"),
    ("WorldBegin\nTranslate 1 2 3 ]\nWorldEnd\n", "scene.rib:2: ']' without '['"),
    ("WorldBegin\nPatch \"bicubic\" \"P\" [0 0 0]\nWorldEnd\n", "scene.rib:2: P: expected 48 numbers, got 3"),
    ("WorldBegin\nReadArchive \"missing.rib\"\nWorldEnd\n", "scene.rib:2: ReadArchive: cannot read"),
    ("WorldBegin\nPatchMesh \"bicubic\" 5 \"nonperiodic\" 4 \"nonperiodic\" \"P\" [" + "0 0 0 " * 20 + "]\nWorldEnd\n",
     "scene.rib:2: 5 x 4 points: along u, a nonperiodic mesh (step 3) needs 4 + k * 3 points, got 5"),
    ("WorldBegin\nColor [1 1]\nWorldEnd\n", "scene.rib:2: expected 3 numbers, got 2"),
    ("Format 10 10 1\n", "no WorldBegin/WorldEnd"),
    ("WorldBegin\n\"P\"\nWorldEnd\n", "scene.rib:1: WorldBegin takes no arguments, got 1"),
    ("WorldBegin\nTranslate [1\n 2e] 3\nWorldEnd\n", "scene.rib:3: '2e' is not a number"),
    ("WorldBegin\nColor [1\n 0.5\xa00.2]\nWorldEnd\n", "scene.rib:3: '0.5\\xa00.2' is not a number"),
    ("WorldBegin\n1abc\nWorldEnd\n", "scene.rib:2: unexpected '1'"),
])
def test_malformed_rib_is_an_error_naming_file_and_line(tmp_path, text, message):
    (tmp_path / "scene.rib").write_text(text)
    with pytest.raises(RibError) as e:
        read_rib(tmp_path / "scene.rib")
    assert message in str(e.value)


def test_a_file_ending_in_a_comment_without_a_newline_reads(tmp_path):
    """The comment at the end is taken whole (it was once read back into as a request)."""
    (tmp_path / "scene.rib").write_text("Format 8 8 1\nWorldBegin\nWorldEnd\n# the end")
    (frame,) = read_rib(tmp_path / "scene.rib")
    assert (frame.scene.width, frame.scene.height) == (8, 8)


def test_requests_outside_the_subset_warn_once_each_with_their_line(tmp_path):
    (tmp_path / "scene.rib").write_text('Hider "hidden"\nWorldBegin\nSphere 1 -1 1 360\nOpacity [0.5 0.5 0.5]\nWorldEnd\n')
    with pytest.warns(RibWarning) as record:
        (frame,) = read_rib(tmp_path / "scene.rib")
    text = [str(w.message) for w in record]
    assert sum(":1: Hider" in t for t in text) == 1 and sum(":3: Sphere" in t for t in text) == 1
    assert sum(":4: Opacity" in t for t in text) == 1 and len(text) == 3
    assert len(frame.scene.patches) == 0


def test_cli_renders_a_rib_file(rib_dir, tmp_path):
    import subprocess, sys
    out = tmp_path / "out.png"
    p = subprocess.run([sys.executable, "-m", "patchcl", "render", str(rib_dir / "scene.rib"), "-o", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert out.exists()
    (tmp_path / "bad.rib").write_text("WorldBegin\nTranslate 1\nWorldEnd\n")
    p = subprocess.run([sys.executable, "-m", "patchcl", "render", str(tmp_path / "bad.rib"), "-o", str(out) + "2.png"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and "bad.rib:2:" in p.stderr and "Traceback" not in p.stderr
    assert not Path(str(out) + "2.png").exists()


def test_fuzz_truncated_and_mutated_rib_gives_errors_or_scenes(rib_dir):
    """Every prefix of the test file at 40 cut points, and 200 single-character mutations: each read
    ends in a Scene or a RibError/SceneError, never another exception (and never a hang: the reader
    is a single pass)."""
    rng = np.random.default_rng(5)
    cuts = sorted(set(rng.integers(0, len(RIB), 40).tolist()))
    texts = [RIB[:c] for c in cuts]
    for _ in range(200):
        k = int(rng.integers(0, len(RIB)))
        texts.append(RIB[:k] + rng.choice(list('[]"#0.-e x\n')) + RIB[k + 1:])
    outcomes = {"scene": 0, "error": 0}
    for text in texts:
        (rib_dir / "scene.rib").write_text(text)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                read_rib(rib_dir / "scene.rib")
                outcomes["scene"] += 1
            except patchcl.SceneError:
                outcomes["error"] += 1
    assert outcomes["scene"] and outcomes["error"]


@pytest.mark.skipif(not SHARED_RIB.is_dir(), reason="../shared/data/rib is absent (the public RIB files are read there)")
@pytest.mark.parametrize("name, coverage", [("aqsis_periodic_test.rib", (0.2, 0.4)), ("aqsis_sticky.rib", (0.2, 0.4)),
                                            ("ncca_teapot.rib", (0.1, 0.5))])
def test_public_rib_files_render(tmp_path, name, coverage):
    path = SHARED_RIB / name
    if name == "ncca_teapot.rib":   # an archive without a camera: wrapped
        path = tmp_path / "wrap.rib"
        path.write_text(f'Format 64 48 1\nProjection "perspective" "fov" 40\nTranslate 0 -1 9\nRotate -100 1 0 0\n'
                        f'WorldBegin\nLightSource "distantlight" 1 "from" [0 0 -1] "to" [0 0 0]\n'
                        f'ReadArchive "{SHARED_RIB / name}"\nWorldEnd\n')
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RibWarning)
        (frame,) = read_rib(path)
    r = patchcl.render(frame.scene, patchcl.RenderOptions(width=64, height=48))
    assert coverage[0] <= r.alpha.mean() <= coverage[1], r.alpha.mean()


def test_cli_renders_every_frame_to_its_displays(tmp_path):
    """Two FrameBegin frames, each to its Display with its mode's channels (z: one Z channel, rgb:
    no alpha), relative to the current folder; -o with several frames is refused."""
    import subprocess, sys
    import OpenImageIO as oiio
    patch = 'Patch "bilinear" "P" [-1 -1 0 1 -1 0 -1 1 0 1 1 0]'
    (tmp_path / "two.rib").write_text(
        f'FrameBegin 1\nDisplay "f1.exr" "file" "z"\nDisplay "+f1.png" "file" "rgba"\nFormat 32 24 1\n'
        f'WorldBegin\nTranslate 0 0 3\n{patch}\nWorldEnd\nFrameEnd\n'
        f'FrameBegin 2\nDisplay "f2.png" "file" "rgb"\nFormat 32 24 1\nWorldBegin\nTranslate 0 0 4\n{patch}\n'
        f'WorldEnd\nFrameEnd\n')
    p = subprocess.run([sys.executable, "-m", "patchcl", "render", "two.rib", "-q"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    spec = {n: oiio.ImageInput.open(str(tmp_path / n)).spec() for n in ("f1.exr", "f1.png", "f2.png")}
    assert list(spec["f1.exr"].channelnames) == ["Z"] and spec["f1.png"].nchannels == 4 and spec["f2.png"].nchannels == 3
    z = oiio.ImageBuf(str(tmp_path / "f1.exr")).get_pixels(oiio.FLOAT)[..., 0]
    assert np.isclose(np.nanmin(z), 3.0, rtol=1e-5)   # the patch 3 units down the view axis
    p = subprocess.run([sys.executable, "-m", "patchcl", "render", "two.rib", "-o", "x.png"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and "2 frames" in p.stderr and not (tmp_path / "x.png").exists()


SHADOW_RIB = """# frame 1: the depth from the light ("zfile"); MakeShadow; frame 2: the picture under a shadowspot
FrameBegin 1
  Display "light.z" "zfile" "z"
  Format 256 256 1
  Projection "perspective" "fov" 75
  Rotate -90 1 0 0
  Translate 0 -4 0
  WorldBegin
    Patch "bilinear" "P" [-4 0 -4  4 0 -4  -4 0 4  4 0 4]
    Patch "bilinear" "P" [-1 1.2 -0.4  1 1.2 -0.4  -1 1.2 1.6  1 1.2 1.6]
  WorldEnd
FrameEnd
MakeShadow "light.z" "light.shd"
FrameBegin 2
  Display "picture.exr" "file" "rgba"
  Format 80 80 1
  Projection "perspective" "fov" 45
  Rotate -36.87 1 0 0
  Translate 0 -6 8
  WorldBegin
    LightSource "shadowspot" 1 "intensity" [16] "from" [0 4 0] "to" [0 0 0] "coneangle" [0.6] "shadowname" ["light.shd"] "bias" [0.01] "samples" [1]
    Surface "matte"
    Patch "bilinear" "P" [-4 0 -4  4 0 -4  -4 0 4  4 0 4]
    Patch "bilinear" "P" [-1 1.2 -0.4  1 1.2 -0.4  -1 1.2 1.6  1 1.2 1.6]
  WorldEnd
FrameEnd
"""


def test_shadowspot_from_a_zfile_frame_matches_the_shadow_rays(tmp_path):
    """RenderMan's way: a frame from the light writes a "zfile", MakeShadow makes it the map, and a
    shadowspot of the next frame reads it (its projection carried from the first frame's world to
    the second's). The shadowed floor pixels (lit by the cone without the shadow, black with it)
    are the float64 truth's, which casts a shadow ray per sample, but within a ring of its outline."""
    import subprocess, sys, dataclasses
    import OpenImageIO as oiio
    import patchcl.truth as truth
    from conftest import _ring, boundary
    (tmp_path / "shadow.rib").write_text(SHADOW_RIB)
    p = subprocess.run([sys.executable, "-m", "patchcl", "render", "shadow.rib", "-q"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    color = oiio.ImageBuf(str(tmp_path / "picture.exr")).get_pixels(oiio.FLOAT)[..., :3]
    import os
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        scene = read_rib(tmp_path / "shadow.rib")[1].scene
    finally:
        os.chdir(cwd)
    unshadowed = dataclasses.replace(scene, lights=(dataclasses.replace(scene.lights[0], shadow=None),))
    lit = patchcl.render(unshadowed, patchcl.RenderOptions(aovs=("uv",)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        t = truth.cast(scene)
    cone = (lit.patch == 0) & (t.patch == 0) & (lit.color.max(-1) > 0.05)
    dark, dark_t = cone & (color.max(-1) < 1e-3), cone & (t.color.max(-1) < 1e-3)
    assert dark_t.sum() > 100 and (cone & ~dark_t).sum() > 100
    mismatch = dark ^ dark_t
    assert _ring(boundary(dark_t))[mismatch].all(), np.argwhere(mismatch & ~_ring(boundary(dark_t)))[:5].tolist()


def test_patchmesh_st_is_varying_per_patch_corner(tmp_path):
    """A 7 x 4 Bezier PatchMesh (2 x 1 patches) with st at its 3 x 2 patch corners, u fastest: each
    patch's corners (u, v) = 00, 10, 01, 11 get their own."""
    pts = " ".join(f"{i} {j} 0" for j in range(4) for i in range(7))
    st = "0 0  0.5 0.1  1 0.2  0 1  0.5 0.9  1 0.8"
    (tmp_path / "m.rib").write_text(f'WorldBegin\nTranslate 0 0 5\nPatchMesh "bicubic" 7 "nonperiodic" 4 "nonperiodic" '
                                    f'"P" [{pts}] "st" [{st}]\nWorldEnd\n')
    (frame,) = read_rib(tmp_path / "m.rib")
    np.testing.assert_allclose(frame.scene.patch_st, [[[0, 0], [0.5, 0.1], [0, 1], [0.5, 0.9]],
                                                      [[0.5, 0.1], [1, 0.2], [0.5, 0.9], [1, 0.8]]])


@pytest.mark.parametrize("basis, step, wrap", [("bezier", 3, "nonperiodic"), ("b-spline", 1, "periodic"),
                                               ("catmull-rom", 1, "periodic"), ("hermite", 2, "nonperiodic"),
                                               ("power", 4, "nonperiodic")])
def test_each_basis_in_a_rib_mesh_gives_the_json_mesh_bit_for_bit(tmp_path, basis, step, wrap):
    """Basis and PatchMesh in RIB against the JSON mesh with the same basis, periodic or not: the
    same patches and the same frame."""
    nu = 8 if wrap == "periodic" else 4 + 2 * step
    rng = np.random.default_rng(7)
    a = 2 * np.pi * np.arange(nu) / nu
    mesh = np.stack([np.stack([np.cos(a) * (1 + 0.3 * j), np.sin(a) * (1 + 0.3 * j), 0.5 * j + 0 * a], -1)
                     for j in range(4)], 1) + rng.normal(scale=0.02, size=(nu, 4, 3))   # mesh[i][j]
    if basis in ("hermite", "power"):
        mesh = rng.normal(scale=0.3, size=(nu, 4, 3)) + mesh
    pts = " ".join(f"{float(x)!r} {float(y)!r} {float(z)!r}" for j in range(4) for (x, y, z) in mesh[:, j])
    vb = {"bezier": ("bezier", 3), "b-spline": ("b-spline", 1), "catmull-rom": ("bezier", 3), "hermite": ("bezier", 3),
          "power": ("power", 4)}[basis]
    (tmp_path / "m.rib").write_text(
        f'Format 40 40 1\nProjection "perspective" "fov" 50\nTranslate 0 -0.8 6\nWorldBegin\n'
        f'Basis "{basis}" {step} "{vb[0]}" {vb[1]}\nPatchMesh "bicubic" {nu} "{wrap}" 4 "nonperiodic" "P" [{pts}]\n'
        f'WorldEnd\n')
    (frame,) = read_rib(tmp_path / "m.rib")
    doc = {"image": {"width": 40, "height": 40},
           "camera": {"eye": [0, 0, 0], "look_at": [0, 0, -1], "up": [0, 1, 0], "fov_y": 50},
           "lights": [], "materials": {"m": {"color": [1, 1, 1], "ka": 1.0, "kd": 1.0, "ks": 0.0}},
           "objects": [{"mesh": mesh.tolist(), "basis": [basis, vb[0]], "periodic": [wrap == "periodic", False],
                        "material": "m", "transform": {"matrix": (FLIP @ _tr(0, -0.8, 6)).tolist()}}]}
    want = patchcl.scene_from_dict(doc)
    np.testing.assert_array_equal(frame.scene.patches, want.patches)
    a_, b_ = (patchcl.render(s, patchcl.RenderOptions(aovs=("uv",))) for s in (frame.scene, want))
    assert a_.alpha.sum() > 50
    np.testing.assert_array_equal(a_.z, b_.z)
    np.testing.assert_array_equal(a_.uv, b_.uv)


def test_exposure_maps_the_colour(tmp_path):
    """RIB Exposure (image.exposure): colour (gain c)^(1/gamma), alpha and depth untouched."""
    base = 'Format 24 24 1\n{}WorldBegin\nLightSource "ambientlight" 1 "intensity" 0.3\nTranslate 0 0 4\n' \
           'Patch "bilinear" "P" [-1 -1 0 1 -1 0 -1 1 0 1 1 0]\nWorldEnd\n'
    (tmp_path / "a.rib").write_text(base.format(""))
    (tmp_path / "b.rib").write_text(base.format("Exposure 2 2.2\n"))
    a, b = (patchcl.render(read_rib(tmp_path / n)[0].scene, patchcl.RenderOptions()) for n in ("a.rib", "b.rib"))
    assert a.alpha.sum() > 20
    np.testing.assert_allclose(b.color, (2 * a.color) ** (1 / 2.2), rtol=1e-6)
    np.testing.assert_array_equal(b.alpha, a.alpha)

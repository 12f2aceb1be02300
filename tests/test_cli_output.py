"""The command line, the image files it writes, and the README's commands (smoke tests)."""
import os
import subprocess
import sys

import numpy as np
import OpenImageIO as oiio
import pytest

import patchcl
from conftest import ROOT, TEAPOT, make_scene, flat_patch


def run(*args, cwd=None):
    return subprocess.run(list(args), capture_output=True, text=True, cwd=cwd, timeout=300)


def readme_command(prefix):
    """The command line of the README's set-up block that starts with `prefix`."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    for line in text.splitlines():
        for part in line.strip().split("&&"):
            if part.strip().startswith(prefix):
                return part.strip()
    raise AssertionError(f"README has no command starting with {prefix!r}")


def test_readme_render_command_writes_the_teapot(tmp_path):
    cmd = readme_command("patchcl render")
    args = cmd.split()
    out = args[args.index("-o") + 1]
    # Same command, run from the project root, with the output moved into tmp_path.
    args[args.index("-o") + 1] = str(tmp_path / out)
    p = run(*args, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    img = oiio.ImageBuf(str(tmp_path / out))
    spec = img.spec()
    scene = patchcl.load_scene(TEAPOT)
    assert (spec.width, spec.height) == (scene.width, scene.height)
    alpha = img.get_pixels(oiio.FLOAT)[..., 3]
    # The teapot covers about 24% of the frame at this camera (the peer renderer's coverage).
    assert 0.2 < (alpha > 0).mean() < 0.28


def test_python_dash_m_and_devices_list_pocl():
    p = run(sys.executable, "-m", "patchcl", "devices")
    assert p.returncode == 0 and "Portable Computing Language" in p.stdout and "(default)" in p.stdout


def test_help_documents_every_option():
    """Every RenderOptions field has its flag, with the start of its doc, in render's, explain's
    and (but for those marked bench=False: size, device, progress, samples) bench's --help; the list comes
    from the dataclass."""
    import dataclasses
    for command in ("render", "explain", "bench"):
        p = run(sys.executable, "-m", "patchcl", command, "--help")
        assert p.returncode == 0
        text = " ".join(p.stdout.split())          # argparse's line wrapping undone
        fields = dataclasses.fields(patchcl.RenderOptions)
        if command == "bench":
            assert {f.name for f in fields if f.metadata.get("bench") is False} == {"width", "height", "device",
                                                                                  "progress", "samples"}
            assert "--samples LIST" in text   # bench's own: a list of sample counts, interleaved
        for f in fields:
            if f.metadata.get(command) is False:
                continue
            flag = "--aov" if f.name == "aovs" else "--" + f.name.replace("_", "-")
            assert flag in text, (command, flag)
            assert " ".join(f.metadata["doc"].split()[:4]) in text, (command, f.name)
    p = run(sys.executable, "-m", "patchcl", "render", "--help")
    for flag in ("--stats", "-o", "--verify", "--verify-max-seconds", "-q"):
        assert flag in p.stdout


@pytest.mark.parametrize("scene_text, message", [
    ('{"camera": {"eye": [0,-5,1], "look_at": [0,0,0]}, "objects": [{"bpt": "nope.bpt"}]}',
     "objects[0].bpt: cannot read"),
    ('{"camera": {"eye": [0,-5,1], "look_at": [0,0,0], "fov_y": "wide"}, "objects": []}',
     'camera.fov_y: expected a number in (0, 180), got "wide"'),
    ('{"camera": {"eye": [0,-5,1], "look_at": [0,0,0]}, "objects": [{"patches": [[[[0,0,0]]]]}], }',
     "invalid JSON"),
    ('{"camera": {"eye": [0,-5,1], "look_at": [0,0,0]}, "objects": [{"patches": '
     '[[[[NaN,0,0],[0,1,0],[0,2,0],[0,3,0]],[[1,0,0],[1,1,0],[1,2,0],[1,3,0]],'
     '[[2,0,0],[2,1,0],[2,2,0],[2,3,0]],[[3,0,0],[3,1,0],[3,2,0],[3,3,0]]]]}]}',
     "objects[0].patches[0]: control point [0][0] is not finite"),
])
def test_scene_errors_are_one_line_without_traceback(tmp_path, scene_text, message):
    path = tmp_path / "bad.json"
    path.write_text(scene_text)
    p = run("patchcl", "render", str(path), "-o", str(tmp_path / "x.png"))
    assert p.returncode == 2
    assert "Traceback" not in p.stderr
    assert p.stderr.startswith(f"patchcl: error: {path}") and message in p.stderr
    assert not (tmp_path / "x.png").exists()


def test_unknown_key_warns_and_bad_flags_fail_cleanly(tmp_path):
    path = tmp_path / "warn.json"
    path.write_text('{"camera": {"eye": [0,-5,1], "look_at": [0,0,0], "colour": 1}, "objects": []}')
    p = run("patchcl", "render", str(path), "-o", str(tmp_path / "x.png"), "--width", "8", "--height", "8")
    assert p.returncode == 0 and "warning" in p.stderr and "camera.colour: unknown key" in p.stderr
    for args, message in ((["-o", str(tmp_path / "x.bmp")], "unsupported image format"),
                          (["-o", str(tmp_path / "no" / "x.png")], "does not exist"),
                          (["-o", str(tmp_path / "x.png"), "--aov", "depthz"], "unknown output 'depthz'"),
                          (["-o", str(tmp_path / "x.png"), "--budget-mib", "0.001"], "too small"),
                          (["-o", str(tmp_path / "x.png"), "--budget-mib", "inf"], "budget_mib"),
                          (["-o", str(tmp_path / "x.png"), "--device", ""], "empty"),
                          (["-o", str(tmp_path / "x.png"), "--width", "0"], "width"),
                          (["-o", str(tmp_path / "x.png"), "--device", "no-such-device"], "no platform or device")):
        p = run("patchcl", "render", str(TEAPOT), *args)
        assert p.returncode in (1, 2) and message in p.stderr and "Traceback" not in p.stderr, (args, p.stderr)


def _small_render(aovs=("normal", "uv")):
    corners = [(-1, -1, -4), (1, -1, -4), (-1, 1, -4), (1, 1, -4)]
    scene = make_scene([flat_patch(corners)], width=24, height=16)
    return patchcl.render(scene, patchcl.RenderOptions(aovs=aovs))


def test_exr_holds_every_channel_exactly(tmp_path):
    r = _small_render()
    path = tmp_path / "f.exr"
    patchcl.write_image(path, r)
    buf = oiio.ImageBuf(str(path))
    names = list(buf.spec().channelnames)
    assert set(names) == {"R", "G", "B", "A", "Z", "N.x", "N.y", "N.z", "patch", "u", "v"}
    px = buf.get_pixels(oiio.FLOAT)
    ch = lambda n: px[..., names.index(n)]
    np.testing.assert_array_equal(np.stack([ch("R"), ch("G"), ch("B")], -1), r.color)
    np.testing.assert_array_equal(ch("Z"), r.z)
    np.testing.assert_array_equal(ch("patch"), r.patch.astype(np.float32))
    np.testing.assert_array_equal(np.stack([ch("N.x"), ch("N.y"), ch("N.z")], -1), r.normal)
    np.testing.assert_array_equal(np.stack([ch("u"), ch("v")], -1), r.uv)
    assert buf.spec().get_string_attribute("Software").startswith("patchcl")
    assert len(buf.spec().getattribute("worldToCamera")) == 16


def test_8bit_outputs_are_srgb_encoded(tmp_path):
    r = _small_render(aovs=())
    encode = lambda c: np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.clip(c, 0, 1) ** (1 / 2.4) - 0.055)
    for ext, channels in ((".png", 4), (".tif", 4), (".jpg", 3)):
        path = tmp_path / f"f{ext}"
        patchcl.write_image(path, r)
        px = oiio.ImageBuf(str(path)).get_pixels(oiio.FLOAT)
        assert px.shape == (16, 24, channels)
        tol = 1.0 / 255 if ext != ".jpg" else 0.06   # JPEG is lossy
        assert np.abs(px[..., :3] - encode(np.clip(r.color, 0, 1))).max() <= tol, ext
    with pytest.raises(ValueError, match="was not rendered"):
        patchcl.write_image(tmp_path / "f.exr", r, aovs=("normal",))


def test_8bit_codes_are_openimageios_conversion():
    """output._code8 (a table lookup) against OpenImageIO's own colour conversion and float -> uint8
    conversion of the same values, a million in [0, 1.2), the edge values and the float32
    neighbours of every step: equal, but within 16 float32 ulps of a step, where OpenImageIO's
    curve is not monotone (its float pow wiggles there), by at most one code, at fewer than 100 of
    the 1.1 million values and about 760 near-step ones."""
    from patchcl.output import _code8, _code_table, _srgb8
    rng = np.random.default_rng(7)
    x = np.concatenate([rng.random(10 ** 6, dtype=np.float32) * 1.2, rng.random(10 ** 5, dtype=np.float32) * 1e-3,
                        np.array([np.nan, np.inf, -np.inf, -1, -0.0, 0, 1e-38, 1, 2], np.float32)])

    def oiio_codes(values, srgb):
        v = np.repeat(values[None, :, None], 3, axis=2)
        v = _srgb8(v) if srgb else v
        return oiio.ImageBuf(np.ascontiguousarray(v, dtype=np.float32)).get_pixels(oiio.UINT8)[0, :, 0]

    for curve in ("srgb", "linear"):
        steps = _code_table(curve)[1]
        steps = np.sort(steps[np.isfinite(steps)])
        values = np.concatenate([x, steps, np.nextafter(steps, np.float32(0)), np.nextafter(steps, np.float32(2))])
        diff = _code8(values, curve).astype(int) - oiio_codes(values, curve == "srgb")
        bits, step_bits = values.view(np.int32).astype(np.int64), steps.view(np.int32).astype(np.int64)
        k = np.clip(np.searchsorted(step_bits, bits), 1, len(step_bits) - 1)
        ulps = np.minimum(np.abs(bits - step_bits[k - 1]), np.abs(bits - step_bits[k]))
        off = diff != 0
        assert np.abs(diff).max() <= 1 and (ulps[off] <= 16).all(), (curve, values[off & (ulps > 16)][:5])
        assert off.sum() < 100, (curve, off.sum())


def test_pyopencl_ctx_picks_the_device_and_bad_values_are_named(tmp_path):
    env = dict(os.environ, PYOPENCL_CTX="0:0")
    out = tmp_path / "x.png"
    p = subprocess.run(["patchcl", "render", str(TEAPOT), "-o", str(out), "--width", "16", "--height", "16"],
                       capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 0 and out.exists(), p.stderr
    env["PYOPENCL_CTX"] = "7:3"
    p = subprocess.run(["patchcl", "render", str(TEAPOT), "-o", str(out)], capture_output=True, text=True,
                       env=env, timeout=300)
    assert p.returncode == 1 and "PYOPENCL_CTX '7:3': no device 7:3" in p.stderr


def test_a_closed_pipe_ends_quietly(tmp_path):
    """`patchcl render ... --stats | head -1`: once the reader has gone, exit 141 (128 + SIGPIPE)
    without an error line or a traceback; the image was written before the table was printed."""
    out = tmp_path / "p.png"
    read, write = os.pipe()
    os.close(read)   # gone before anything is printed: the first print meets a closed pipe, every time
    p = subprocess.run([sys.executable, "-m", "patchcl", "render", str(TEAPOT), "-o", str(out), "--width", "16",
                        "--height", "16", "--stats"], stdout=write, stderr=subprocess.PIPE, text=True)
    os.close(write)
    assert p.returncode == 141 and "error" not in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert out.exists()


@pytest.mark.parametrize("background", [(0, 0, 0), (0.2, 0.5, 0.1)])
def test_8bit_rgba_files_hold_the_surface_colour_with_unassociated_alpha(tmp_path, background):
    """An ambient-lit square (one colour S everywhere on it) at 4x4 samples: its edge pixels'
    PNG and TIFF colour, read as stored, is sRGB(S) (within 2 codes where alpha >= 0.1, since the
    coverage divides it), and alpha is the coverage; composited over the background they give
    the render's colour; JPEG holds the render's colour itself."""
    from conftest import scene_dict
    d = scene_dict([flat_patch([(-1.03, -0.71, -3), (1.2, -0.9, -3), (-0.8, 1.13, -3), (0.97, 1.0, -3)])],
                   width=40, height=32, lights=[{"type": "ambient", "intensity": 1.0}],
                   material={"color": [0.6, 0.3, 0.9], "ka": 1, "kd": 0, "ks": 0})
    d["image"].update(background=list(background), samples=4)
    r = patchcl.render(patchcl.scene_from_dict(d))
    part = (r.alpha >= 0.1) & (r.alpha < 0.99)
    assert part.sum() > 20
    enc = lambda c: np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.clip(c, 0, 1) ** (1 / 2.4) - 0.055)
    dec = lambda e: np.where(e <= 0.04045, e / 12.92, ((e + 0.055) / 1.055) ** 2.4)
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    for ext in (".png", ".tif"):
        patchcl.write_image(tmp_path / f"s{ext}", r)
        f = oiio.ImageInput.open(str(tmp_path / f"s{ext}"), config)
        px = f.read_image(oiio.FLOAT)
        f.close()
        assert np.abs(px[part][:, :3] - enc(np.array([0.6, 0.3, 0.9]))).max() <= 2 / 255, ext
        np.testing.assert_allclose(px[..., 3], r.alpha, atol=0.5 / 255 + 1e-6)
        over = dec(px[..., :3]) * px[..., 3:] + (1 - px[..., 3:]) * np.asarray(background)
        assert np.abs(enc(over) - enc(r.color)).max() <= 2 / 255, ext
    patchcl.write_image(tmp_path / "s.jpg", r)
    jpg = oiio.ImageBuf(str(tmp_path / "s.jpg")).get_pixels(oiio.FLOAT)
    off = lambda c: np.abs(jpg[part] - enc(np.clip(c, 0, 1))[part]).mean()   # lossy: nearer the render than S
    assert off(r.color) < off(np.broadcast_to(np.array([0.6, 0.3, 0.9], np.float32), r.color.shape)) / 2


def test_an_8bit_file_without_alpha_holds_the_colour_as_rendered(tmp_path):
    """A PNG of R G B only (a RIB Display "rgb") has nothing to composite with: it holds the colour
    as rendered (over the background), as JPEG does, not the unassociated surface colour."""
    from conftest import scene_dict
    d = scene_dict([flat_patch([(-1.03, -0.71, -3), (1.2, -0.9, -3), (-0.8, 1.13, -3), (0.97, 1.0, -3)])],
                   width=40, height=32, lights=[{"type": "ambient", "intensity": 1.0}],
                   material={"color": [0.6, 0.3, 0.9], "ka": 1, "kd": 0, "ks": 0})
    d["image"].update(background=[0.2, 0.5, 0.1], samples=4)
    r = patchcl.render(patchcl.scene_from_dict(d))
    part = (r.alpha >= 0.1) & (r.alpha < 0.99)
    enc = lambda c: np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.clip(c, 0, 1) ** (1 / 2.4) - 0.055)
    patchcl.write_image(tmp_path / "rgb.png", r, channels=("R", "G", "B"))
    f = oiio.ImageInput.open(str(tmp_path / "rgb.png"))
    assert f.spec().nchannels == 3
    px = f.read_image(oiio.FLOAT)
    f.close()
    assert part.sum() > 20 and np.abs(px - enc(np.clip(r.color, 0, 1))).max() <= 1 / 255

"""Nothing lost on a bad disk, a kill or a huge frame (host/output.py, host/memory.py), and the
edges of a render: views float32 or float64 cannot resolve, values beyond float32 range, and the
command line's own checks.

Faults are injected for real where the machine allows: a full file system is a small tmpfs (as
root; skipped with the reason elsewhere), a kill is a signal to a subprocess whose write is held
half-way, a machine too small is a lowered RLIMIT_AS. Each checks the file left at the target
(the old one, byte for byte), that no temporary file is left (except after SIGKILL, and then only
under its .partial name), the exit status and the one `patchcl: error:` line.
"""
import errno
import json
import os
import resource
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

import patchcl
from patchcl import explain, memory, output
from conftest import TEAPOT, flat_patch, make_scene, scene_dict

OLD = b"the previous good file\n"


def run(*args, timeout=300, **kw):
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, timeout=timeout, **kw)


def error_lines(stderr):
    return [l for l in stderr.splitlines() if l.startswith("patchcl: error:")]


def leftovers(folder):
    return sorted(p.name for p in Path(folder).iterdir() if p.name.endswith(output.PARTIAL_SUFFIX))


@pytest.fixture
def full_disk(tmp_path):
    """A 16 KiB tmpfs: room for the old file, not for a 512x512 image."""
    mnt = tmp_path / "full"
    mnt.mkdir()
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16k", "tmpfs", str(mnt)], capture_output=True, text=True)
    if p.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({p.stderr.strip() or 'not root'}); the writer-made-to-fail "
                    "tests cover the same path")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


@pytest.mark.parametrize("ext", [".png", ".jpg", ".tif", ".exr"])
def test_a_full_disk_is_an_error_and_keeps_the_old_file(full_disk, ext):
    target = full_disk / f"t{ext}"
    target.write_bytes(OLD)
    p = run("patchcl", "render", TEAPOT, "--width", "512", "--height", "512", "-o", target)
    assert p.returncode == 1, p.stderr
    lines = error_lines(p.stderr)
    assert len(lines) == 1 and str(target) in lines[0] and "No space left on device" in lines[0], p.stderr
    assert "Traceback" not in p.stderr and "wrote" not in p.stdout
    assert target.read_bytes() == OLD
    assert leftovers(full_disk) == []


def _small_result(aovs=("normal", "uv")):
    return patchcl.render(make_scene([flat_patch([(-1, -1, -3), (1, -1, -3), (-1, 1, -3), (1, 1, -3)])],
                                     width=24, height=16), patchcl.RenderOptions(aovs=aovs))


@pytest.mark.parametrize("stage", ["copy", "encode"])
def test_a_writer_made_to_fail_keeps_the_old_file(tmp_path, monkeypatch, stage):
    """The same path without a tmpfs: the copy to the disk fails as a full disk does (ENOSPC), or
    OpenImageIO's encoder reports a failure."""
    target = tmp_path / "t.png"
    target.write_bytes(OLD)
    if stage == "copy":
        def failing_copy(src, dst):
            os.write(dst, b"half an image")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        monkeypatch.setattr(output, "_copy", failing_copy)
    else:
        monkeypatch.setattr(oiio.ImageOutput, "write_image", lambda self, *a, **k: False)
    with pytest.raises(output.WriteError, match=r"t\.png: cannot write"):
        patchcl.write_image(target, _small_result())
    assert target.read_bytes() == OLD and leftovers(tmp_path) == []


def test_without_a_memfd_the_image_is_encoded_into_the_temporary_file(tmp_path, monkeypatch):
    """The fallback where the OS has no memfd writes the same bytes."""
    r = _small_result()
    for ext in (".exr", ".png"):
        patchcl.write_image(tmp_path / f"a{ext}", r)
        monkeypatch.setattr(output, "_memfd", lambda: None)
        patchcl.write_image(tmp_path / f"b{ext}", r)
        monkeypatch.undo()
        a, b = (oiio.ImageBuf(str(tmp_path / f"{n}{ext}")).get_pixels(oiio.FLOAT) for n in "ab")
        np.testing.assert_array_equal(a, b)
    assert leftovers(tmp_path) == []


# A child that renders, then writes with its copy to the disk held half-way until it is killed.
_HELD_WRITE = textwrap.dedent("""
    import os, sys, time
    from patchcl import cli, output
    def held_copy(src, dst):
        os.write(dst, b"half an image")
        print("writing", flush=True)
        time.sleep(60)
    output._copy = held_copy
    sys.exit(cli.main(["render", sys.argv[1], "--width", "64", "--height", "64", "-o", sys.argv[2]]))
""")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL])
def test_a_kill_during_the_write_keeps_the_old_file(tmp_path, sig):
    target = tmp_path / "big.exr"
    target.write_bytes(OLD)
    child = subprocess.Popen([sys.executable, "-c", _HELD_WRITE, str(TEAPOT), str(target)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "writing"
        child.send_signal(sig)
        _, err = child.communicate(timeout=60)
    finally:
        child.kill()
    assert target.read_bytes() == OLD
    if sig == signal.SIGKILL:
        assert child.returncode == -signal.SIGKILL
        assert all(n.startswith("big.exr.") for n in leftovers(tmp_path))   # may be left, under that name
    else:
        assert child.returncode == 128 + sig, err
        word = "terminated" if sig == signal.SIGTERM else "interrupted"
        assert err.strip().splitlines()[-1] == f"patchcl: {word}; {target} was not written (a file there " \
                                               "before is unchanged)"
        assert "Traceback" not in err and leftovers(tmp_path) == []


def test_an_interrupt_held_over_the_rename_says_the_file_was_written(tmp_path, monkeypatch):
    """SIGINT arriving while the new file is renamed into place is held until it is there: the
    KeyboardInterrupt then carries `written`, and the file is the new, whole image."""
    target = tmp_path / "t.png"
    target.write_bytes(OLD)
    real = os.replace

    def replace_with_a_signal(a, b):
        os.kill(os.getpid(), signal.SIGINT)
        real(a, b)
    monkeypatch.setattr(output.os, "replace", replace_with_a_signal)
    with pytest.raises(KeyboardInterrupt) as info:
        patchcl.write_image(target, _small_result())
    assert info.value.written == str(target)
    assert oiio.ImageInput.open(str(target)).spec().width == 24 and leftovers(tmp_path) == []


def test_a_rewrite_keeps_the_permissions_and_follows_a_symbolic_link(tmp_path):
    real_file = tmp_path / "real.png"
    real_file.write_bytes(OLD)
    os.chmod(real_file, 0o640)
    link = tmp_path / "link.png"
    link.symlink_to(real_file)
    patchcl.write_image(link, _small_result())
    assert link.is_symlink() and oiio.ImageInput.open(str(real_file)).spec().width == 24
    assert real_file.stat().st_mode & 0o777 == 0o640


# --------------------------------------------------------------------------------------------
# Host memory.

def _limited(limit_bytes):
    return lambda: resource.setrlimit(resource.RLIMIT_AS, (limit_bytes, limit_bytes))


def test_a_frame_that_cannot_fit_is_refused_before_it_is_allocated(tmp_path):
    probe = ("import sys\nfrom patchcl import cli\nrc = cli.main(sys.argv[1:])\n"   # VmHWM: this process's own peak
             "print('maxrss_kib', open('/proc/self/status').read().split('VmHWM:')[1].split()[0], file=sys.stderr)\n"
             "sys.exit(rc)")
    p = run(sys.executable, "-c", probe, "render", TEAPOT, "--width", "20000", "--height", "20000",
            "-o", tmp_path / "w.png", preexec_fn=_limited(6 * 2**30), timeout=120)
    assert p.returncode == 2, p.stderr
    lines = error_lines(p.stderr)
    assert len(lines) == 1 and f"width, height (options): a 20000x20000 render to {tmp_path / 'w.png'} needs about" in lines[0]
    assert "address-space limit (ulimit -v: 6.00 GiB" in lines[0]
    maxrss = int(p.stderr.split("maxrss_kib")[1].split()[0]) * 1024
    assert maxrss < 2**30          # nothing of the 12.7 GiB was allocated
    assert not (tmp_path / "w.png").exists()


def test_the_same_limit_lets_a_frame_that_fits_render(tmp_path):
    p = run("patchcl", "render", TEAPOT, "--width", "256", "--height", "256", "-o", tmp_path / "s.png",
            preexec_fn=_limited(6 * 2**30), timeout=120)
    assert p.returncode == 0, p.stderr


_PEAK = textwrap.dedent("""
    import json, sys
    import patchcl
    from patchcl import memory, output
    from patchcl.device import SORT_TILE, select_device
    from patchcl.frame import host_unified
    from patchcl.bound_split import worklist_bytes
    size, path, aovs = int(sys.argv[1]), sys.argv[2], tuple(a for a in sys.argv[3].split(",") if a)
    scene = patchcl.load_scene(sys.argv[4])
    patchcl.write_image(path, patchcl.render(scene, patchcl.RenderOptions(width=32, height=32, aovs=aovs)))
    status = lambda key: int(open("/proc/self/status").read().split(key + ":")[1].split()[0]) * 1024
    with open("/proc/self/clear_refs", "w") as f:   # the peak (VmHWM) from here; ru_maxrss would keep
        f.write("5")                                # the parent's RSS at the fork
    base = status("VmRSS")
    options = patchcl.RenderOptions(width=size, height=size, aovs=aovs)
    patchcl.write_image(path, patchcl.render(scene, options))
    peak = status("VmHWM")
    dev = select_device(None)
    kind = output.FORMATS[path[path.rindex("."):]]
    est = (memory.render_bytes(size, size, len(scene.patches), aovs, worklist_bytes(options, dev),
                               host_unified(dev), True, SORT_TILE)
           + memory.write_bytes(size, size, kind, len(aovs)))
    print(json.dumps({"measured": peak - base, "estimate": est, "pixels": size * size}))
""")


@pytest.mark.parametrize("ext,aovs", [(".png", ""), (".jpg", ""), (".exr", "normal,uv")])
def test_the_memory_estimate_bounds_the_measured_peak(tmp_path, ext, aovs):
    """At 1536x1536 the resident memory a render and its write add stays under the estimate, and
    the estimate is not far above it (at most 3x, plus the worklist budget and fixed part)."""
    p = run(sys.executable, "-c", _PEAK, 1536, tmp_path / f"p{ext}", aovs, TEAPOT)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout.strip().splitlines()[-1])
    assert r["measured"] <= r["estimate"], r
    assert r["estimate"] <= 3 * r["measured"] + 256 * 2**20 + memory.FIXED_BYTES, r


def test_available_names_the_tightest_limit():
    probe = "from patchcl import memory; print(memory.available()[1])"
    p = run(sys.executable, "-c", probe, preexec_fn=_limited(5 * 2**30))
    assert p.returncode == 0 and p.stdout.startswith("the process's address-space limit (ulimit -v: 5.00 GiB"), p
    room, _ = memory.available()
    assert 0 < room <= memory._field(memory._read("/proc/meminfo"), b"MemTotal")


# --------------------------------------------------------------------------------------------
# explain and a cache that changes under it.

_CHURN = textwrap.dedent("""
    import os, sys, time
    top, stop = sys.argv[1], time.monotonic() + float(sys.argv[2])
    k = 0
    while time.monotonic() < stop:
        d = os.path.join(top, f"{k % 7:02d}", f"prog{k}")
        os.makedirs(d, exist_ok=True)
        for n in range(4):
            with open(os.path.join(d, f"tmp{n}"), "w") as f:
                f.write("x" * 100)
        for n in range(4):
            os.unlink(os.path.join(d, f"tmp{n}"))
        os.rmdir(d)
        k += 1
""")


def test_explain_tolerates_a_cache_that_changes_under_it(tmp_path, monkeypatch):
    cache = tmp_path / "kcache"
    (cache / "00" / "kept").mkdir(parents=True)
    (cache / "00" / "kept" / "program.bc").write_bytes(b"x" * 4096)
    monkeypatch.setenv("POCL_CACHE_DIR", str(cache))
    churn = subprocess.Popen([sys.executable, "-c", _CHURN, str(cache), "20"])
    try:
        time.sleep(0.5)
        for _ in range(400):
            pocl = explain.caches(None, {})["pocl"]
            assert pocl["programs"] >= 1 and pocl["size_mib"] >= 4096 / 2**20 - 0.01
    finally:
        churn.kill()
        churn.wait()


# --------------------------------------------------------------------------------------------
# Views and values at the edge of float32 and float64 (issue items 5-7).

def _scene_file(tmp_path, name, **camera):
    d = json.loads(TEAPOT.read_text())
    d["objects"][0]["bpt"] = str(TEAPOT.parent / d["objects"][0]["bpt"])
    d["camera"].update(camera)
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(d))
    return path, d


@pytest.mark.parametrize("fov,message", [
    (5e-324, "camera.fov_y: 4.94066e-324 degrees: the focal length, inf pixels, is beyond float32 range"),
    (1e-20, "camera.fov_y: 1e-20 degrees magnifies the surface beyond what float64 control points resolve"),
    (1e-30, "camera.fov_y: 1e-30 degrees magnifies the surface beyond what float64 control points resolve"),
])
def test_a_view_too_narrow_to_resolve_is_an_error_not_an_empty_image(tmp_path, fov, message):
    path, _ = _scene_file(tmp_path, "narrow", fov_y=fov)
    p = run("patchcl", "render", path, "--width", "64", "--height", "64", "-o", tmp_path / "n.png")
    assert p.returncode == 2 and error_lines(p.stderr) == [l for l in p.stderr.splitlines() if "error" in l]
    assert f"{path}: {message}" in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "n.png").exists()


@pytest.mark.parametrize("fov", [1e-9, 1e-13])
def test_an_extreme_zoom_float64_resolves_renders_the_exact_edge(fov):
    """A square whose edge x = 0 runs through the view axis, tilted so that depth varies: at these
    fields of view the host splits it in float64 into pieces float32 resolves, and the image is
    covered exactly left of the centre column, at the analytic depth of the plane."""
    d = 5.0
    # the plane z = -d - 0.5 x (camera looks down -z from the origin), x in [-1, 0], y in [-1, 1]
    sq = flat_patch([(-1, -1, -d + 0.5), (0, -1, -d), (-1, 1, -d + 0.5), (0, 1, -d)])
    scene = make_scene([sq], width=64, height=64, fov_y=fov, near=0.1)
    r = patchcl.render(scene, patchcl.RenderOptions())
    want = np.zeros((64, 64), bool)
    want[:, :32] = True
    np.testing.assert_array_equal(r.alpha > 0, want)
    np.testing.assert_allclose(r.z[want], d, rtol=1e-6)


def test_values_beyond_float32_name_the_file_and_key(tmp_path):
    cases = {
        "eye": ({"eye": [1e300, 0, 0]}, "objects[0]: patch 0 lies beyond float32 range from the eye"),
        "near": ({"near": 1e300}, "camera.near: 1e+300 is beyond float32 range"),
    }
    for name, (camera, message) in cases.items():
        path, _ = _scene_file(tmp_path, name, **camera)
        p = run("patchcl", "render", path, "--width", "16", "--height", "16", "-o", tmp_path / "x.png")
        assert p.returncode == 2 and f"{path}: {message}" in p.stderr, (name, p.stderr)
    path, d = _scene_file(tmp_path, "light")
    d["lights"][0]["intensity"] = 1e39
    path.write_text(json.dumps(d))
    p = run("patchcl", "render", path, "--width", "16", "--height", "16", "-o", tmp_path / "x.png")
    assert p.returncode == 2 and f"{path}: lights[0].intensity: colour * intensity, 1e+39, is beyond float32" in p.stderr
    assert "overflow" not in p.stderr.replace("beyond float32", "")
    path, d = _scene_file(tmp_path, "size")
    d["image"] = {"width": 1000000, "height": 1000000}
    path.write_text(json.dumps(d))
    p = run("patchcl", "render", path, "-o", tmp_path / "x.png")
    assert p.returncode == 2 and f"{path}: image.width, image.height: a 1000000x1000000 image needs" in p.stderr


def test_a_shaded_colour_beyond_float32_is_an_error(tmp_path):
    """Each value fits float32, their product in the shading does not: the image is refused."""
    d = scene_dict([flat_patch([(-1, -1, -3), (1, -1, -3), (-1, 1, -3), (1, 1, -3)])], width=16, height=16,
                   lights=[{"type": "ambient", "intensity": 1e37}],
                   material={"color": [1, 1, 1], "ka": 1e6, "kd": 0, "ks": 0})
    path = tmp_path / "hot.json"
    path.write_text(json.dumps(d))
    p = run("patchcl", "render", path, "-o", tmp_path / "x.exr")
    assert p.returncode == 2 and f"{path}: lights, materials: the shaded colour overflows float32" in p.stderr
    assert not (tmp_path / "x.exr").exists()


# --------------------------------------------------------------------------------------------
# The command line's own checks and documents against behaviour (item 9).

def test_bad_flag_values_are_refused(tmp_path):
    out = tmp_path / "x.png"
    for flags, message in ((["--aov", ","], "aovs: ',' has an empty name"),
                           (["--aov", "normal,"], "aovs: 'normal,' has an empty name"),
                           (["--verify-max-seconds", "-1"], "--verify-max-seconds: expected a number of seconds > 0"),
                           (["-o", tmp_path / "missing" / "x.png"], "does not exist")):
        args = ["patchcl", "render", TEAPOT, "--width", "8", "--height", "8"]
        p = run(*args, *(flags if "-o" in flags else ["-o", out, *flags]))
        assert p.returncode == 2 and message in p.stderr, (flags, p.stderr)
    p = run("patchcl", "--version")
    assert p.returncode == 0 and p.stdout.strip() == f"patchcl {patchcl.__version__}"


def test_bench_json_out_into_a_missing_folder_fails_before_the_benchmark(tmp_path):
    p = run("patchcl", "bench", "--sizes", "16", "--runs", "1000", "--no-latency",
            "--json-out", tmp_path / "missing" / "b.json", timeout=60)
    assert p.returncode == 2 and "folder" in p.stderr and "does not exist" in p.stderr and not p.stdout


def test_bench_finds_its_default_scene_outside_the_source_tree(tmp_path):
    p = run("patchcl", "bench", "--sizes", "16", "--runs", "1", "--warmup", "0", "--no-latency", "--json",
            "--json-out", tmp_path / "b.json", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    report = json.loads((tmp_path / "b.json").read_text())
    assert report["scene"].endswith("teapot.json") and report["devices"][0]["sizes"]


def test_exr_channels_and_every_format_metadata_are_as_documented(tmp_path):
    r = _small_result()
    patchcl.write_image(tmp_path / "f.exr", r)
    assert oiio.ImageInput.open(str(tmp_path / "f.exr")).spec().channelnames == (
        "R", "G", "B", "A", "Z", "patch", "u", "v", "N.x", "N.y", "N.z")
    for ext in (".exr", ".png", ".tif", ".jpg"):
        patchcl.write_image(tmp_path / f"m{ext}", r)
        spec = oiio.ImageInput.open(str(tmp_path / f"m{ext}")).spec()
        assert spec.get_string_attribute("Software") == f"patchcl {patchcl.__version__}", ext
        meta = json.loads(spec.get_string_attribute("ImageDescription"))["patchcl"]
        assert meta["device"] == r.stats.device and "render_ms" not in meta, ext
        np.testing.assert_array_equal(meta["camera_from_world"], r.view.camera_from_world)
        assert meta["focal_px"] == r.view.focal_px and meta["near"] == r.view.near


def test_stats_say_the_first_render_compiles_kernels_inside_host_time():
    r = _small_result(aovs=())
    text = r.stats.table().splitlines()[3]
    if r.stats.build_ms:
        assert "not in it" in text and "inside host+other" in text
    else:
        assert text.endswith("(programs built before)")


def test_a_file_system_sendfile_cannot_write_to_gets_plain_writes(tmp_path, monkeypatch):
    """os.sendfile answering EINVAL (a file system without splice) falls back to plain writes: the
    same file."""
    r = _small_result()
    patchcl.write_image(tmp_path / "a.exr", r)

    def no_sendfile(*a):
        raise OSError(errno.EINVAL, os.strerror(errno.EINVAL))
    monkeypatch.setattr(output.os, "sendfile", no_sendfile)
    patchcl.write_image(tmp_path / "b.exr", r)
    a, b = (oiio.ImageBuf(str(tmp_path / n)).get_pixels(oiio.FLOAT) for n in ("a.exr", "b.exr"))
    np.testing.assert_array_equal(a, b)
    assert leftovers(tmp_path) == []


def test_a_point_light_beyond_float32_names_its_key(tmp_path):
    path, d = _scene_file(tmp_path, "light_far")
    d["lights"].append({"type": "point", "position": [1e39, 0, 0], "intensity": 1})
    path.write_text(json.dumps(d))
    p = run("patchcl", "render", path, "--width", "16", "--height", "16", "-o", tmp_path / "x.png")
    assert p.returncode == 2 and f"{path}: lights[2].position[0]: 1e+39 is beyond float32 range" in p.stderr, p.stderr

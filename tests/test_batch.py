"""Batch renders (host/batch.py, patchcl render --frames): frame ranges and output names by fileseq,
the animation (keys linear and Catmull-Rom, the turntable) against analytic values, and sequences
from the command line: resume, failing frames, the JSON log, interrupts and kills that leave no
partial file under a final name."""
import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import patchcl
from patchcl.batch import Animation, BatchError, frame_list, output_name
from conftest import ROOT, TEAPOT

TURNTABLE = ROOT / "scenes" / "turntable.json"


@pytest.mark.parametrize("spec, frames", [("1-5", [1, 2, 3, 4, 5]), ("1-10x3", [1, 4, 7, 10]), ("1,5,9", [1, 5, 9]),
                                          ("-2-2", [-2, -1, 0, 1, 2]), ("3", [3]), ("5-1", [5, 4, 3, 2, 1])])
def test_frame_ranges(spec, frames):
    assert frame_list(spec) == frames


@pytest.mark.parametrize("spec", ["1-", "a-b", "", "1-10x"])
def test_bad_frame_ranges_are_refused(spec):
    with pytest.raises(BatchError, match="--frames"):
        frame_list(spec)


@pytest.mark.parametrize("pattern, frame, name", [("out/t.%04d.exr", 7, "out/t.0007.exr"), ("t.####.png", 12, "t.0012.png"),
                                                  ("t.@.png", 3, "t.3.png"), ("t.%04d.png", -3, "t.-003.png")])
def test_output_names(pattern, frame, name):
    assert output_name(pattern, frame) == name


def test_an_output_without_the_frame_is_refused():
    with pytest.raises(BatchError, match="%04d or ####"):
        output_name("out.png", 1)


def _doc(**anim):
    d = json.loads(TEAPOT.read_text())
    d["animation"] = anim
    return d


def test_keys_interpolate_linearly_and_by_catmull_rom():
    keys = [{"frame": 1, "camera": {"fov_y": 30}}, {"frame": 11, "camera": {"fov_y": 50}},
            {"frame": 21, "camera": {"fov_y": 40}}, {"frame": 31, "camera": {"fov_y": 40}}]
    lin = Animation(_doc(keys=keys), str(TEAPOT))
    assert lin.document(6)["camera"]["fov_y"] == pytest.approx(40.0)
    assert lin.document(-5)["camera"]["fov_y"] == 30 and lin.document(99)["camera"]["fov_y"] == 40
    cr = Animation(_doc(keys=keys, interpolation="catmull-rom"), str(TEAPOT))
    # Catmull-Rom through the keys, the end's neighbour mirrored: p(-1) = 2 p0 - p1 = 10
    p = [10.0, 30.0, 50.0, 40.0]
    t = 0.5
    want = 0.5 * (2 * p[1] + (-p[0] + p[2]) * t + (2 * p[0] - 5 * p[1] + 4 * p[2] - p[3]) * t ** 2
                  + (-p[0] + 3 * p[1] - 3 * p[2] + p[3]) * t ** 3)
    assert cr.document(6)["camera"]["fov_y"] == pytest.approx(want)
    assert cr.document(11)["camera"]["fov_y"] == pytest.approx(50.0)


def test_object_and_light_keys():
    d = _doc(keys=[{"frame": 0, "objects": {"teapot": {"transform": {"translate": [0, 0, 0]}}},
                    "lights": [{}, {"intensity": 0.0}]},
                   {"frame": 10, "objects": {"teapot": {"transform": {"translate": [2, 0, 0]}}},
                    "lights": [{}, {"intensity": 1.0}]}])
    d["objects"][0]["transform"] = {"translate": [0, 0, 0]}
    a = Animation(d, str(TEAPOT))
    doc = a.document(5)
    assert doc["objects"][0]["transform"]["translate"] == pytest.approx([1, 0, 0])
    assert doc["lights"][1]["intensity"] == pytest.approx(0.5)
    s5, s0 = a.scene(5), a.scene(0)
    np.testing.assert_allclose(s5.patches - s0.patches, np.broadcast_to([1.0, 0, 0], s0.patches.shape), atol=1e-12)


@pytest.mark.parametrize("anim, message", [
    (dict(keys=[{"frame": 1, "objects": {"kettle": {}}}]), "no object named 'kettle'"),
    (dict(keys=[{"frame": 1, "camera": {"eye": [1, 2]}}]), "camera.eye: expected the scene's shape [3]"),
    (dict(keys=[{"frame": 1, "camera": {"focus": 2}}]), "camera.focus: not in the scene"),
    (dict(keys=[{"camera": {}}]), "animation.keys[0].frame: expected a number"),
    (dict(interpolation="cubic"), "animation.interpolation"),
    (dict(turntable={"frames": 0}), "animation.turntable.frames"),
    (dict(spin=1), "animation.spin: unknown key"),
])
def test_bad_animations_name_the_key(anim, message):
    with pytest.raises(BatchError) as e:
        Animation(_doc(**anim), str(TEAPOT))
    assert message in str(e.value)


def test_turntable_orbits_the_look_at_point():
    a = Animation(json.loads(TURNTABLE.read_text()), str(TURNTABLE))
    cam = json.loads(TURNTABLE.read_text())["camera"]
    at, eye = np.array(cam["look_at"]), np.array(cam["eye"])
    for f in (1, 7, 13, 25):
        e = np.array(a.document(f)["camera"]["eye"])
        assert np.linalg.norm(e - at) == pytest.approx(np.linalg.norm(eye - at))
        assert e[2] == pytest.approx(eye[2])   # about the z axis
        ang = math.atan2(*(e - at)[[1, 0]]) - math.atan2(*(eye - at)[[1, 0]])
        assert (ang - 2 * math.pi * (f - 1) / 24 + math.pi) % (2 * math.pi) - math.pi == pytest.approx(0, abs=1e-9)


def _run(*args, cwd, **kw):
    return subprocess.run([sys.executable, "-m", "patchcl", "render", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, timeout=600, **kw)


def test_a_sequence_renders_resumes_and_logs(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    p = _run(TURNTABLE, "--frames", "1-4", "-o", "out/t.%04d.png", "--width", "32", "--height", "32",
             "--json-log", "log.jsonl", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert sorted(os.listdir(out)) == [f"t.{f:04d}.png" for f in range(1, 5)]
    assert "4 rendered, 0 skipped" in p.stderr
    lines = [json.loads(l) for l in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [l["frame"] for l in lines] == [1, 2, 3, 4] and {l["status"] for l in lines} == {"rendered"}
    assert all(l["ms"] > 0 and l["stats"]["width"] == 32 for l in lines)
    (out / "t.0002.png").unlink()
    p = _run(TURNTABLE, "--frames", "1-4", "-o", "out/t.%04d.png", "--width", "32", "--height", "32", cwd=tmp_path)
    assert p.returncode == 0 and "1 rendered, 3 skipped" in p.stderr, p.stderr
    p = _run(TURNTABLE, "--frames", "1-4", "-o", "out/t.%04d.png", "--width", "32", "--height", "32", "--overwrite",
             "-q", cwd=tmp_path)
    assert p.returncode == 0 and p.stderr == "", p.stderr


def test_a_failing_frame_does_not_stop_the_others(tmp_path):
    d = json.loads(TURNTABLE.read_text())
    d["animation"]["keys"] = [{"frame": 2, "camera": {"fov_y": 35}}, {"frame": 3, "camera": {"fov_y": -35}},
                              {"frame": 4, "camera": {"fov_y": 35}}]
    d["objects"][0]["bpt"] = str(ROOT / "scenes" / "teapot.bpt")
    (tmp_path / "s.json").write_text(json.dumps(d))
    p = _run("s.json", "--frames", "1-5", "-o", "f.%04d.png", "--width", "24", "--height", "24", cwd=tmp_path)
    assert p.returncode == 1
    assert "frame 3: FAILED" in p.stderr and "camera.fov_y" in p.stderr and "Traceback" not in p.stderr
    assert sorted(os.listdir(tmp_path)) == ["f.0001.png", "f.0002.png", "f.0004.png", "f.0005.png", "s.json"]


@pytest.mark.parametrize("how", [signal.SIGINT, pytest.param(signal.SIGKILL, marks=pytest.mark.slow)])
def test_a_killed_sequence_leaves_whole_files_and_resumes(tmp_path, how):
    """Killed once the first frames are written: every file under a final name reads whole, no
    temporary file stays behind after SIGINT (one line, status 130), and a second run renders
    only the missing frames."""
    args = [sys.executable, "-m", "patchcl", "render", str(TURNTABLE), "--frames", "1-40", "-o", "t.%04d.exr",
            "--width", "64", "--height", "64"]
    proc = subprocess.Popen(args, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while time.time() < deadline and len([n for n in os.listdir(tmp_path) if n.endswith(".exr")]) < 3:
        time.sleep(0.05)
    proc.send_signal(how)
    _, err = proc.communicate(timeout=120)
    names = os.listdir(tmp_path)
    finals = sorted(n for n in names if n.endswith(".exr"))
    assert 3 <= len(finals) < 40
    import OpenImageIO as oiio
    for n in finals:
        buf = oiio.ImageBuf(str(tmp_path / n))
        assert buf.spec().width == 64 and not buf.has_error, n
    if how == signal.SIGINT:
        assert proc.returncode == 130 and "Traceback" not in err and not [n for n in names if "partial" in n]
    p = _run(TURNTABLE, "--frames", "1-40", "-o", "t.%04d.exr", "--width", "64", "--height", "64", cwd=tmp_path)
    assert p.returncode == 0 and f"{40 - len(finals)} rendered, {len(finals)} skipped" in p.stderr, p.stderr


@pytest.mark.slow
@pytest.mark.parametrize("how", [signal.SIGINT, signal.SIGKILL])
def test_good_files_being_overwritten_survive_a_kill(tmp_path, how):
    """40 good frames at 48x48, then --overwrite at 64x64 killed midway: every file under a final
    name is whole, either the old frame byte for byte or a whole new one, and some of each."""
    size = ["--width", "48", "--height", "48"]
    assert _run(TURNTABLE, "--frames", "1-40", "-o", "t.%04d.exr", "-q", *size, cwd=tmp_path).returncode == 0
    old = {n: (tmp_path / n).read_bytes() for n in os.listdir(tmp_path)}
    args = [sys.executable, "-m", "patchcl", "render", str(TURNTABLE), "--frames", "1-40", "-o", "t.%04d.exr",
            "--overwrite", "--width", "64", "--height", "64"]
    proc = subprocess.Popen(args, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while time.time() < deadline and sum((tmp_path / n).read_bytes() != d for n, d in old.items()) < 3:
        time.sleep(0.02)
    proc.send_signal(how)
    proc.communicate(timeout=120)
    import OpenImageIO as oiio
    finals = sorted(n for n in os.listdir(tmp_path) if n.endswith(".exr"))
    assert finals == sorted(old)
    new = 0
    for n in finals:
        data = (tmp_path / n).read_bytes()
        if data != old[n]:
            buf = oiio.ImageBuf(str(tmp_path / n))
            assert buf.spec().width == 64 and not buf.has_error and buf.get_pixels().shape == (64, 64, 5), n
            new += 1
    assert 3 <= new < 40


def test_frames_in_process_are_deterministic():
    a = Animation(json.loads(TURNTABLE.read_text()), str(TURNTABLE))
    opts = patchcl.RenderOptions(width=32, height=32)
    first = [patchcl.render(a.scene(f), opts).color for f in (1, 2, 3)]
    again = [patchcl.render(a.scene(f), opts).color for f in (3, 1, 2)]
    for x, y in zip(first, [again[1], again[2], again[0]]):
        np.testing.assert_array_equal(x, y)

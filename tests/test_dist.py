"""Frames over Dask (host/dist.py, patchcl render --workers/--scheduler): a 2-worker LocalCluster
gives the same files, byte for byte, as the in-process loop, with either side writing; a worker
killed mid-run loses no frame; the refusals say what to do; and the README's two-terminal cluster
(dask scheduler, dask worker) serves --scheduler."""
import json
import os
import signal
import subprocess
import sys
import time

import pytest

pytest.importorskip("distributed")

from patchcl import dist  # noqa: E402
from patchcl.batch import BatchError, load_animation  # noqa: E402
from patchcl.cli import main  # noqa: E402
from patchcl.options import RenderOptions  # noqa: E402
from conftest import ROOT  # noqa: E402

TURNTABLE = ROOT / "scenes" / "turntable.json"
SIZE = ["--width", "64", "--height", "48"]


def _files(folder):
    return {n: (folder / n).read_bytes() for n in sorted(os.listdir(folder)) if n.endswith((".png", ".exr"))}


@pytest.fixture(scope="module")
def in_process(tmp_path_factory):
    """The 6-frame turntable rendered by the in-process loop: {name: bytes}, PNG and EXR."""
    d = tmp_path_factory.mktemp("local")
    for ext in ("png", "exr"):
        assert main(["render", str(TURNTABLE), "--frames", "1-6", "-o", str(d / f"t.%04d.{ext}"), "-q", *SIZE]) == 0
    return _files(d)


@pytest.mark.parametrize("write_on", ["workers", "client"])
def test_two_workers_give_the_in_process_files_byte_for_byte(tmp_path, in_process, write_on):
    log = tmp_path / "log.jsonl"
    for ext in ("png", "exr"):
        assert main(["render", str(TURNTABLE), "--frames", "1-6", "-o", str(tmp_path / f"t.%04d.{ext}"), "-q",
                     "--workers", "2", "--write-on", write_on, "--json-log", str(log), *SIZE]) == 0
    got = _files(tmp_path)
    assert sorted(got) == sorted(in_process) and len(got) == 12
    for name, data in in_process.items():
        assert got[name] == data, name
    entries = [json.loads(x) for x in log.read_text().splitlines()]
    assert sorted(e["frame"] for e in entries) == sorted(2 * list(range(1, 7)))
    assert all(e["status"] == "rendered" and e["worker"].startswith("tcp://") for e in entries)
    assert not [n for n in os.listdir(tmp_path) if "partial" in n]


def test_a_rerun_on_workers_skips_the_frames_there(tmp_path, in_process, capsys):
    for f in (2, 5):
        (tmp_path / f"t.{f:04d}.png").write_bytes(in_process[f"t.{f:04d}.png"])
    assert main(["render", str(TURNTABLE), "--frames", "1-6", "-o", str(tmp_path / "t.%04d.png"),
                 "--workers", "1", *SIZE]) == 0
    assert "4 rendered, 2 skipped" in capsys.readouterr().err
    assert _files(tmp_path) == {n: d for n, d in in_process.items() if n.endswith(".png")}


def test_a_failing_frame_is_reported_and_the_rest_arrive(tmp_path, capsys):
    doc = json.loads(TURNTABLE.read_text())
    doc["objects"][0]["bpt"] = str(ROOT / "scenes" / "teapot.bpt")
    doc["animation"]["keys"] = [{"frame": 1, "camera": {"fov_y": 35}}, {"frame": 6, "camera": {"fov_y": 200}}]
    scene = tmp_path / "bad.json"
    scene.write_text(json.dumps(doc))
    assert main(["render", str(scene), "--frames", "1-6", "-o", str(tmp_path / "t.%04d.png"), "-q",
                 "--workers", "2", *SIZE]) == 1
    err = capsys.readouterr().err
    good = sorted(n for n in os.listdir(tmp_path) if n.endswith(".png"))
    assert "FAILED" in err and "fov_y" in err and "failed" in err and 1 <= len(good) < 6, err


@pytest.mark.slow
@pytest.mark.parametrize("write_on", ["workers", "client"])
def test_a_worker_killed_mid_run_loses_no_frame(tmp_path, write_on):
    """At the first frame back while a worker has frames in its hands, the one with the most is
    SIGKILLed: its frames are rendered again (by the other or by its restarted self), every
    frame arrives, and the files are the in-process loop's, byte for byte."""
    anim = load_animation(str(TURNTABLE))
    opts = RenderOptions(width=160, height=120)
    out = tmp_path / "dask"
    out.mkdir()
    jobs = [(f, (lambda f=f: anim.scene(f)), [(str(out / f"t.{f:04d}.exr"), (None, None))]) for f in range(1, 17)]
    killed = []
    with dist.Cluster(2) as cluster:
        pids = cluster.client.run(os.getpid)

        def say(line):
            if not killed and "rendered" in line:
                held = cluster.client.processing()
                victim = max(pids, key=lambda w: len(held.get(w, ())))
                if held.get(victim):   # else at the next frame back
                    killed.append((victim, len(held[victim])))
                    os.kill(pids[victim], signal.SIGKILL)

        summary = dist.render_frames_dask(jobs, opts, cluster, write_on=write_on, say=say,
                                          json_log=str(tmp_path / "log.jsonl"))
    assert killed, "no frame was ever in a worker's hands when one came back"
    assert summary["rendered"] == 16 and not summary["failed"], summary
    assert len((tmp_path / "log.jsonl").read_text().splitlines()) == 16
    local = tmp_path / "local"
    local.mkdir()
    assert main(["render", str(TURNTABLE), "--frames", "1-16", "-o", str(local / "t.%04d.exr"), "-q",
                 "--width", "160", "--height", "120"]) == 0
    assert _files(out) == _files(local)


def test_refusals_say_what_to_do(tmp_path, monkeypatch, capsys):
    out = str(tmp_path / "t.%04d.png")
    cases = [
        (["--workers", "2"], "go with --frames"),
        (["--frames", "1-2", "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"], "give one of them"),
        (["--frames", "1-2", "--workers", "0"], ">= 1"),
        (["--frames", "1-2", "--write-on", "client"], "--write-on goes with --workers or --scheduler"),
    ]
    for extra, message in cases:
        assert main(["render", str(TURNTABLE), "-o", out, *extra]) == 2
        assert message in capsys.readouterr().err
    from test_rib import SHADOW_RIB   # frame 2 reads the map frame 1 writes
    (tmp_path / "shadow.rib").write_text(SHADOW_RIB)
    assert main(["render", str(tmp_path / "shadow.rib"), "--frames", "1-2", "--workers", "2"]) == 2
    assert "a frame writes a depth map" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "distributed", None)   # Dask not installed
    assert main(["render", str(TURNTABLE), "--frames", "1-2", "-o", out, "--workers", "2"]) == 2
    assert "pip install 'patchcl[dist]'" in capsys.readouterr().err


def test_an_unreachable_scheduler_is_a_clear_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(dist, "CONNECT_SECONDS", 2)
    t0 = time.monotonic()
    assert main(["render", str(TURNTABLE), "--frames", "1-2", "-o", str(tmp_path / "t.%04d.png"),
                 "--scheduler", "tcp://127.0.0.1:9"]) == 2
    err = capsys.readouterr().err
    assert "--scheduler tcp://127.0.0.1:9: cannot connect" in err and "Traceback" not in err, err
    assert time.monotonic() - t0 < 60


@pytest.mark.slow
def test_the_readme_two_terminal_cluster(tmp_path, in_process):
    """dask scheduler and dask worker (as the README starts them) serve --scheduler; files as in-process."""
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    file = tmp_path / "scheduler.json"
    procs = [subprocess.Popen(dask + ["--scheduler-file", str(file), "--port", "0", "--no-dashboard"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        deadline = time.monotonic() + 60
        while not file.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        address = json.loads(file.read_text())["address"]
        for _ in range(2):
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
                 "--resources", "opencl=1", "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        out = tmp_path / "out"
        out.mkdir()
        assert main(["render", str(TURNTABLE), "--frames", "1-6", "-o", str(out / "t.%04d.png"), "-q",
                     "--scheduler", address, *SIZE]) == 0
        assert _files(out) == {n: d for n, d in in_process.items() if n.endswith(".png")}
    finally:
        for p in procs[::-1]:
            p.terminate()
        for p in procs:
            p.wait(timeout=30)


def test_ctrl_c_on_workers_stops_cleanly_and_a_rerun_resumes(tmp_path):
    """SIGINT to the whole process group (a terminal's Ctrl-C reaches the workers too): one line,
    status 130, no traceback from any process, no temporary file; a rerun renders the rest."""
    args = [sys.executable, "-m", "patchcl", "render", str(TURNTABLE), "--frames", "1-300", "-o", "t.%04d.png",
            "--workers", "2", "-q", *SIZE]
    proc = subprocess.Popen(args, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len([n for n in os.listdir(tmp_path) if n.endswith(".png")]) < 5:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "Traceback" not in err and "patchcl: interrupted" in err, err
    done = [n for n in os.listdir(tmp_path) if n.endswith(".png")]
    assert 5 <= len(done) < 300 and not [n for n in os.listdir(tmp_path) if "partial" in n]
    p = subprocess.run([a for a in args if a != "-q"], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0 and f"{300 - len(done)} rendered, {len(done)} skipped" in p.stderr, p.stderr[-2000:]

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
from patchcl.output import write_output  # noqa: E402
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


def _kill_test(tmp_path, write_on):
    anim = load_animation(str(TURNTABLE))
    opts = RenderOptions(width=96, height=72)
    jobs = [(f, (lambda f=f: anim.scene(f)), [(str(tmp_path / f"t.{f:04d}.exr"), (None, None))]) for f in range(1, 11)]
    killed = []
    with dist.Cluster(2) as cluster:
        pids = cluster.client.run(os.getpid)

        def say(line):   # at the first frame back, the other frames are in flight on both workers
            if not killed and "rendered" in line:
                victim = sorted(pids)[0]
                os.kill(pids[victim], signal.SIGKILL)
                killed.append(victim)

        summary = dist.render_frames_dask(jobs, opts, cluster, write_on=write_on, say=say,
                                          write=lambda p, r, how: write_output(p, r, *how))
    return summary, killed


@pytest.mark.slow
def test_a_worker_killed_mid_run_loses_no_frame(tmp_path):
    summary, killed = _kill_test(tmp_path, "workers")
    assert killed and summary["rendered"] == 10 and not summary["failed"], summary
    local = tmp_path / "local"
    local.mkdir()
    assert main(["render", str(TURNTABLE), "--frames", "1-10", "-o", str(local / "t.%04d.exr"), "-q",
                 "--width", "96", "--height", "72"]) == 0
    assert _files(tmp_path) == _files(local)


def test_refusals_say_what_to_do(tmp_path, monkeypatch, capsys):
    out = str(tmp_path / "t.%04d.png")
    cases = [
        (["--workers", "2"], "go with --frames"),
        (["--frames", "1-2", "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"], "give one of them"),
        (["--frames", "1-2", "--workers", "0"], ">= 1"),
    ]
    for extra, message in cases:
        assert main(["render", str(TURNTABLE), "-o", out, *extra]) == 2
        assert message in capsys.readouterr().err
    from test_rib import SHADOW_RIB   # frame 2 reads the map frame 1 writes
    (tmp_path / "shadow.rib").write_text(SHADOW_RIB)
    assert main(["render", str(tmp_path / "shadow.rib"), "--frames", "1-2", "--workers", "2"]) == 2
    assert "MakeShadow reads what an earlier frame wrote" in capsys.readouterr().err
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

"""patchcl bench and patchcl explain (and the tools that wrap them): they run, report every field and
say so when the peer cannot run. No timing is asserted: times on a shared machine say nothing."""
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import OpenImageIO as oiio
import pytest

import patchcl
from patchcl import bench, cli
from conftest import ROOT, TEAPOT, flat_patch, scene_dict

PEERS = ROOT.parent / "shared" / "peers"


def run(*args, **kw):
    return subprocess.run(list(args), capture_output=True, text=True, timeout=300, **kw)


def test_bench_json_has_every_field_and_a_missing_peer_is_reported(tmp_path):
    p = run("patchcl", "bench", "--sizes", "24x16", "--runs", "1", "--warmup", "0", "--no-latency", "--json",
            "--specialise-compare", "--peers", "--peer-dir", str(tmp_path), "-q")
    assert p.returncode == 0, p.stderr
    report = json.loads(p.stdout)
    assert report["command"].startswith("patchcl bench --sizes 24x16")
    assert report["sizes"] == ["24x16"] and report["runs"] == 1
    (dev,) = report["devices"]
    assert dev["device"] and ("PYOPENCL_CTX" in os.environ or "Portable Computing Language" in dev["device"])
    (s,) = dev["sizes"]
    assert (s["width"], s["height"]) == (24, 16)
    for key in ("total_ms", "stages", "host_ms_median", "kernel_ms_median", "transfer_ms_median",
                "items_per_level", "leaves", "leaves_per_s", "samples_per_s", "peak_worklist_bytes",
                "frame_buffer_bytes", "chunks", "defines", "generic"):
        assert key in s, key
    assert set(s["total_ms"]) >= {"median", "min", "max", "spread", "iqr", "all"}
    assert {"clear", "bound_split", "write_tiles", "upload", "readback"} <= set(s["stages"])
    for st in s["stages"].values():
        assert st["launches"] >= 1 and st["ms_median"] >= 0 and "pct_of_frame" in st
    assert s["stages"]["upload"]["kind"] == "transfer" and s["stages"]["bound_split"]["kind"] == "kernel"
    assert sum(s["items_per_level"]) >= s["leaves"] > 0
    # the z-buffer padded to whole 32x32 tiles: 8 B keys and the written mask (a bit a sample), or
    # keys and 32 B hit records where shading is deferred; then colour, alpha and depth, no AOVs
    per_tiled = 8 + 1 / 8 if s["defines"]["OWNED_TILES"] else 8 + 32
    assert s["frame_buffer_bytes"] == 32 * 32 * per_tiled + 24 * 16 * (12 + 4 + 4)
    assert s["generic"]["defines"]["N_DISTANT"] == -1 and s["generic"]["ratio_median"] > 0
    assert "no peer renderer at" in report["peers"]["error"] and report["peers"]["runs"] == []


def test_tools_bench_prints_markdown_reference_and_a_peer_that_cannot_start(tmp_path):
    from patchcl.bench import PEER_SCRIPT
    script = tmp_path / "peers" / PEER_SCRIPT          # a peer folder whatever ../shared holds
    script.parent.mkdir(parents=True)
    script.write_text("raise SystemExit(1)\n")
    p = run(sys.executable, str(ROOT / "tools" / "bench.py"), "--sizes", "32", "--runs", "1", "--warmup", "0",
            "--no-latency", "--reference-size", "16", "--peers", "--peer-dir", str(tmp_path / "peers"),
            "--peer-python", str(tmp_path / "no-python"))
    assert p.returncode == 0, p.stderr
    out = p.stdout
    head = out.split("\n## ")[0]                                    # device and command at the top
    assert "command: `" in head and "tools/bench.py --sizes 32" in head and "\ndevice (default): " in head
    assert "| 32x32 | " in out and "| bound_split | " in out and "| host+other | " in out
    assert "subpatches per level at 32x32:" in out and "faster" in out
    (line,) = [x for x in out.splitlines() if x.startswith("peer:")]
    assert "the peer renderer cannot start" in line and "no such program" in line


def test_bench_reports_a_failing_device_and_exits_1():
    p = run("patchcl", "bench", "--device", "no-such-device", "--sizes", "8", "--runs", "1", "--no-latency", "-q")
    assert p.returncode == 1 and "failed, skipped: DeviceError" in p.stdout and "Traceback" not in p.stderr


def test_sizes_take_n_and_wxh():
    assert bench.parse_sizes("512, 1920x1080,8X4") == [(512, 512), (1920, 1080), (8, 4)]
    for bad in ("", "0", "12xq", "x"):
        with pytest.raises(Exception):
            bench.parse_sizes(bad)


def test_latency_subprocess_reports_cold_and_cached(monkeypatch):
    # Only the plumbing, with a stand-in for the child process (a real cold build takes seconds).
    calls = []

    def fake_run(argv, env, **kw):
        calls.append(env)
        out = {"import_ms": 1, "first_render_ms": 9, "first_build_ms": 5, "first_total_ms": 3,
               "second_render_ms": 2, "second_total_ms": 2}
        return subprocess.CompletedProcess(argv, 0, json.dumps(out) + "\n", "")

    monkeypatch.setattr(bench.subprocess, "run", fake_run)
    lat = bench.first_render_latency(TEAPOT, patchcl.RenderOptions(width=8, height=8))
    assert lat["cold"]["first_render_ms"] == 9 and lat["cached"]["first_build_ms"] == 5
    assert calls[0]["POCL_CACHE_DIR"] == calls[1]["POCL_CACHE_DIR"] and "PYOPENCL_NO_CACHE" not in calls[0]
    assert not os.path.exists(calls[0]["POCL_CACHE_DIR"])                # removed afterwards


def _explain(tmp_path, capsys, ks, *flags):
    path = tmp_path / f"ks{ks}.json"
    corners = [(-1, -1, -4), (1, -1, -4), (-1, 1, -4), (1, 1, -4)]
    path.write_text(json.dumps(scene_dict([flat_patch(corners)],
                                          material={"color": [0.5, 0.5, 0.5], "ks": ks, "exponent": 10})))
    assert cli.main(["explain", str(path), *flags]) == 0
    return capsys.readouterr().out


def test_explain_prints_defines_and_follows_the_scene(tmp_path, capsys):
    plain = json.loads(_explain(tmp_path, capsys, 0, "--json"))
    shiny = json.loads(_explain(tmp_path, capsys, 0.5, "--json"))
    assert plain["defines"]["HAS_SPECULAR"] == 0 and shiny["defines"]["HAS_SPECULAR"] == 1
    assert "-DHAS_SPECULAR=0" in plain["programs"]["shade"]["build_options"]
    assert plain["defines"] == {k: int(v) if isinstance(v, bool) else list(v) if isinstance(v, tuple) else v for k, v in
                                patchcl.device.kernel_defines(patchcl.scene_from_dict(json.loads(
                                    (tmp_path / "ks0.json").read_text())), patchcl.RenderOptions(), True,
                                    **patchcl.device.device_traits(patchcl.device.select_device(None))).items()}
    generic = json.loads(_explain(tmp_path, capsys, 0, "--json", "--no-specialise"))
    assert generic["defines"]["HAS_SPECULAR"] == 1 and generic["defines"]["N_DISTANT"] == -1
    text = _explain(tmp_path, capsys, 0, "--aov", "normal", "--no-two-sided")
    assert "HAS_SPECULAR     0" in text and "AOV_NORMAL       1" in text and "TWO_SIDED        0" in text
    assert "specular    off" in text and "shade.cl" in text and "-DAOV_NORMAL=1" in text
    assert "patchcl.device._built" in text and "PoCL" in text and "kcache" in text


@pytest.mark.skipif(not (shutil.which("cpp") or shutil.which("gcc") or shutil.which("clang")),
                    reason="no C preprocessor for explain --source")
def test_explain_source_is_preprocessed_with_the_same_defines(tmp_path, capsys):
    plain = json.loads(_explain(tmp_path, capsys, 0, "--json", "--source"))["programs"]["shade"]
    shiny = json.loads(_explain(tmp_path, capsys, 0.5, "--json", "--source"))["programs"]["shade"]
    assert "-DHAS_SPECULAR=0" in plain["preprocessed_with"] and "source" in plain, plain.get("source_error")
    assert "#if" not in plain["source"] and "#include" not in plain["source"]
    assert "shade" in plain["source"] and len(plain["source"]) < len(shiny["source"])


def test_peer_compare_tool_finds_no_difference_against_itself(tmp_path):
    # A stand-in for the peer's output: this renderer's own frame in the peer's file formats.
    scene = patchcl.load_scene(TEAPOT)
    r = patchcl.render(scene, patchcl.RenderOptions(width=48, height=40))
    rgb = (np.round(np.clip(r.color, 0, 1) * 255)).astype(np.uint8)
    assert oiio.ImageBuf(rgb).write(str(tmp_path / "peer.png"))
    np.save(tmp_path / "peer_depth.npy", r.z)
    p = run(sys.executable, str(ROOT / "tools" / "peer_compare.py"), str(tmp_path / "peer"), "--json")
    assert p.returncode == 0, p.stderr
    m = json.loads(p.stdout)
    assert m["coverage_xor_px"] == 0 and m["rgb_absdiff_mean_255"] == 0 and m["depth_rel_p99"] == 0
    assert m["coverage_peer_only_px"] == 0


@pytest.mark.skipif(not (PEERS / "common" / "teapot_common.py").is_file(), reason="../shared/peers is absent")
def test_teapot_scene_matches_the_peer_scene_and_bpt_round_trips(tmp_path):
    sys.path.insert(0, str(PEERS / "common"))
    try:
        import teapot_common as tc
    finally:
        sys.path.pop(0)
    scene = patchcl.load_scene(TEAPOT)
    meta = json.loads(json.dumps(tc.scene_dict(512, 512)))
    assert bench.scene_mismatches(scene, patchcl.RenderOptions(), meta) == []
    meta["fovy_deg"] = 40.0
    assert any("fov_y" in m for m in bench.scene_mismatches(scene, patchcl.RenderOptions(), meta))
    bench.write_bpt(tmp_path / "t.bpt", scene.patches)
    np.testing.assert_array_equal(tc.load_bpt(str(tmp_path / "t.bpt")).reshape(-1, 4, 4, 3), scene.patches)


@pytest.mark.skipif(not os.environ.get("PATCHCL_PEER_PYTHON"), reason="PATCHCL_PEER_PYTHON (a Python with "
                    "moderngl for the peer, see ../shared/peers/README.md) is not set")
def test_bench_runs_the_peer_when_it_can():
    p = run("patchcl", "bench", "--sizes", "64", "--runs", "1", "--warmup", "0", "--no-latency", "--json",
            "--peers", "--peer-levels", "8", "-q")
    assert p.returncode == 0, p.stderr
    peers = json.loads(p.stdout)["peers"]
    assert "error" not in peers, peers.get("error")
    (e,) = peers["runs"]
    assert e["level"] == 8 and peers["scene_mismatches"] == []
    (o,) = e["ours"]
    assert o["ratio_frame"] > 0 and 0 <= o["depth_rel_mean"] < 0.05 and o["covered_both_px"] > 500


def test_explain_refuses_a_device_that_is_not_there():
    p = run("patchcl", "explain", str(TEAPOT), "--device", "no-such-device")
    assert p.returncode == 1 and "patchcl: error: --device 'no-such-device'" in p.stderr
    assert "Traceback" not in p.stderr


def test_ab_trees_compares_a_tree_with_itself_and_refuses_a_folder_that_is_not_one(tmp_path):
    """tools/ab_trees.py: the installed package against this source tree renders the same frame
    (the kernels are deterministic) and prints a ratio for each; a folder without host/ and kernels/
    is refused by name."""
    p = run(sys.executable, str(ROOT / "tools" / "ab_trees.py"), str(ROOT), "--size", "24", "--runs", "2")
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert lines[0] == "identical colour True, depth True; pixels differing in colour: 0"
    assert len(lines) == 3 and lines[1].startswith("A (installed): frame ") and "x), fastest" in lines[2]
    p = run(sys.executable, str(ROOT / "tools" / "ab_trees.py"), str(tmp_path), "--runs", "1")
    assert p.returncode != 0 and f"{tmp_path}: not a patchcl source tree" in p.stderr


@pytest.mark.slow
def test_cpu_report_names_the_target_and_every_variant_keeps_the_frame(tmp_path):
    """tools/cpu_report.py at 48x48 (its thread scaling and CPU-specific variants): the CPU section
    names the target that device.target_arch chooses, each thread count renders, and every variant
    (each CPU-specific path off, the knobs) gives the default's frame."""
    p = run(sys.executable, str(ROOT / "tools" / "cpu_report.py"), "--size", "48", "--frames", "3", "--skip",
            "machine,peer", "--json-out", str(tmp_path / "r.json"))
    assert p.returncode == 0, p.stderr
    rep = json.loads((tmp_path / "r.json").read_text())
    dev = patchcl.device.select_device(None)
    assert rep["cpu"]["target_arch"] == patchcl.device.target_arch(dev)[0]
    assert f"TARGET_ARCH: `{rep['cpu']['target_arch']}`" in p.stdout
    assert all("median_ms" in row for row in rep["threads"].values()) and len(rep["threads"]) == dev.max_compute_units
    assert len(rep["toggles"]) >= 10 and all(v["identical"] for v in rep["toggles"].values()), rep["toggles"]


def test_bench_rib_parse_reads_what_it_wrote():
    """--rib-parse: a RIB of copies of the scene's patches, read back whole (the count, the render)."""
    p = run("patchcl", "bench", "--sizes", "32", "--runs", "1", "--warmup", "0", "--no-latency", "--json",
            "--rib-parse", "64", "-q")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)["rib_parse"]
    assert r["patches"] == 64 and r["size"] == "32x32"
    assert r["parse_ms_min"] > 0 and r["render_ms_min"] > 0 and r["bytes"] > 64 * 48 * 2


def test_bench_sequence_renders_every_frame_here_and_on_workers():
    """--sequence with --workers: the turntable's frames through the local loop (with and without
    files) and a LocalCluster, all rendered and none failed; --workers alone is refused."""
    pytest.importorskip("distributed")
    p = run("patchcl", "bench", "--sizes", "32", "--runs", "2", "--warmup", "0", "--no-latency", "--json",
            "--sequence", "4", "--workers", "1", "-q")
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout)
    q = rep["sequence"]
    assert q["frames"] == 4 and q["failed"] == 0 and q["dask"]["frames"] == 4 and q["dask"]["failed"] == 0
    assert q["single_frame_ms_median"] == rep["devices"][0]["sizes"][0]["total_ms"]["median"]
    p = run("patchcl", "bench", "--workers", "2")
    assert p.returncode == 2 and "goes with --sequence" in p.stderr

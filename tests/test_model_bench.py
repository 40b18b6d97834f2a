"""The benchmarks run end to end (engine and model), their dense twin mirrors the sparse layer list, the
360-degree input holds every in-grid LiDAR point, and the growth fit is a least-squares line."""

from __future__ import annotations


import numpy as np
import pytest
import torch

from occmodel.model import checkpoint as ckpt
from occmodel import geometry
from occmodel.bench.engine import _fit, format_table, run_engine_bench
from occmodel.bench.model import SWEEPS_360, DenseTwin, format_report, fuse_for, run_model_bench
from occmodel.model.fusion import CHANNELS, FRONT_ONLY, fuse
from occmodel.model.network import ModelConfig, OccupancyNet

TINY = dict(enc_channels=[4, 8, 8], sem_channels=[4, 8, 8])


def test_dense_twin_has_the_same_layers_and_output_grid():
    cfg = ModelConfig(**TINY)
    twin, net = DenseTwin(cfg).eval(), OccupancyNet(cfg)
    conv_sparse = sum(1 for n, p in net.named_parameters() if p.dim() == 3)  # sparse conv weights (K, Cin, Cout)
    conv_dense = sum(1 for m in twin.modules() if isinstance(m, (torch.nn.Conv3d, torch.nn.ConvTranspose3d)))
    assert conv_dense == conv_sparse
    with torch.inference_mode():
        y = twin(torch.zeros(1, 4, 200, 200, 16))
    assert y.shape == (1, 18, 200, 200, 16)


def test_model_bench_reports_every_figure(small_dataset, tmp_path):
    torch.manual_seed(0)
    net = OccupancyNet(ModelConfig(**TINY)).eval()
    path = ckpt.save(tmp_path / "m.safetensors", net, np.ones(18))
    res = run_model_bench(small_dataset, path, devices=["cpu"], repeats=2, dense=False, frames=2)
    r = res["results"][0]
    assert r["own"] == "front" and r["batch1"]["own"] and not r["all360"]["own"]
    assert r["batch1"]["total"] > 0 and r["batch1"]["peak_mb"] > 0 and r["batch6"]["per_frame_ms"] > 0
    assert r["batch1"]["old_total"] > 0 and r["all360"]["old_network"] > 0  # the old loop, same run
    assert r["all360"]["voxels"] > r["input_voxels"][0] and r["all360"]["fps"] > 0
    assert (r["all360"]["cameras"], r["all360"]["sweeps"]) == (6, SWEEPS_360)  # the bundled 360 model's input
    assert len(r["sizes"]) == 5 and r["sizes"][0]["voxels"] < r["sizes"][-1]["voxels"]
    text = format_report(res)
    assert "| cpu | front | 1 |" in text and "| cpu | 360 | 1 |" in text and "| cpu | front | 6 |" in text
    assert text.startswith("Machine: ") and f"torch {torch.__version__}" in text and "Targets (cpu" in text


def test_model_bench_times_a_360_checkpoint_on_its_own_input_beside_its_dense_twin(small_dataset, tmp_path):
    torch.manual_seed(0)
    cfg = ModelConfig.for_input(CHANNELS, 3, **TINY)
    path = ckpt.save(tmp_path / "m360.safetensors", OccupancyNet(cfg).eval(), np.ones(18))
    res = run_model_bench(small_dataset, path, devices=["cpu"], repeats=1, dense=True, frames=1, dense_batches=(1,),
                          bf16=True)
    r = res["results"][0]
    a = r["all360"]
    h = r["bf16"]["all360"]  # the bf16 twin's whole frames, alternating with these in the same run
    assert h["voxels"] == a["voxels"] and h["total"] >= h["fusion"] + h["network"] - 1e-6 and h["network"] > 0
    assert r["own"] == "360" and a["own"] and (a["cameras"], a["sweeps"], a["sweeps_used"]) == (6, 3, 3)
    assert a["total"] >= a["fusion"] + a["network"] - 1e-6 and a["fusion"] > 0  # the whole frame, fusion included
    assert r["dense"]["batch1"]["per_frame_ms"] > 0  # the dense twin, same run
    assert r["batch1"]["voxels"] < a["voxels"]  # the front input fed to the same network, as a cost figure
    text = format_report(res)
    row = next(ln for ln in text.splitlines() if ln.startswith("| cpu | 360 | 1 |"))
    assert "6 cams, 3 sweeps, own" in row and row.rstrip(" |").split("|")[-2].strip() != "-"  # dense figures present
    assert "(four frames a second)" in text and "(cameras 6, sweeps 3)" in text
    assert any(ln.startswith("| cpu | 360 | 1 |") and "**bf16**" in ln for ln in text.splitlines())
    assert "At bf16 (--precision bf16" in text


def test_the_other_input_is_laid_out_in_the_networks_channels(small_dataset):
    from occmodel.data.nuscenes import NuScenes

    ds = NuScenes(small_dataset)
    frame = ds.frame(ds.sample_tokens(ds.scenes[0].token)[1])
    cfg360 = ModelConfig.for_input(CHANNELS, 3, **TINY)
    front = fuse_for(frame, cfg360, FRONT_ONLY, 1)  # the paper's input for a six-camera, 3-sweep network
    ref = fuse(frame)
    np.testing.assert_array_equal(front.coords, ref.coords)
    np.testing.assert_array_equal(front.feats[:, :4], ref.feats)
    assert front.feats.shape[1] == 6 and (front.feats[:, 4] == 1).all() and (front.feats[:, 5] == 0).all()
    full = fuse_for(frame, ModelConfig(**TINY), CHANNELS, 3)  # six cameras, 3 sweeps for a front-only network
    ref = fuse(frame, cameras=CHANNELS, sweeps=3)
    assert full.feats.shape[1] == 4
    np.testing.assert_array_equal(full.feats, ref.feats[:, :4])


def test_360_input_holds_every_in_grid_lidar_point(small_dataset):
    from occmodel.data.nuscenes import NuScenes

    ds = NuScenes(small_dataset)
    frame = ds.frame(ds.sample_tokens(ds.scenes[0].token)[0])
    front, full = fuse(frame), fuse_for(frame, ModelConfig(), CHANNELS, 1)  # six cameras, one sweep, 4 channels
    ijk, inside = geometry.points_to_voxels(geometry.transform_points(frame.lidar_to_ego, frame.points[:, :3]))
    assert full.feats.shape[1] == fuse(frame).feats.shape[1]  # the bundled network's channels
    assert {tuple(c) for c in full.coords} == {tuple(c) for c in ijk[inside]}
    assert {tuple(c) for c in front.coords} <= {tuple(c) for c in full.coords} and len(full) > len(front)


def test_growth_fit_recovers_a_line_and_scores_scatter():
    line = [{"voxels": v, "ms": 2.0 + 3.0 * v / 1e4} for v in (10_000, 50_000, 200_000)]
    f = _fit(line, "ms")
    assert abs(f["slope_ms_per_10k"] - 3.0) < 1e-9 and abs(f["intercept_ms"] - 2.0) < 1e-9 and abs(f["r2"] - 1) < 1e-12
    # a V shape has no linear trend: the slope is 0 and R^2 is 0
    v = [{"voxels": 1e4, "ms": 5.0}, {"voxels": 2e4, "ms": 1.0}, {"voxels": 3e4, "ms": 5.0}]
    assert abs(_fit(v, "ms")["slope_ms_per_10k"]) < 1e-12 and abs(_fit(v, "ms")["r2"]) < 1e-12


def test_engine_bench_reports_old_loop_dense_and_growth():
    res = run_engine_bench(voxels=3000, channels=8, repeats=1, dense_repeats=1, progress=False,
                           growth_sizes=(2000, 4000))
    names = [r["layer"] for r in res["rows"]]
    assert names[0] == "subm 3x3x3" and names[-1] == "subm 3x3x3 bf16"
    assert all(r["old_fwd_ms"] > 0 and r["dense_fwd_ms"] > 0 for r in res["rows"][:-1])
    assert len(res["growth"]["points"]) == 2
    text = format_table(res)
    assert text.startswith("Machine: ") and "old loop" in text and "Growth fit" in text
    assert "Faster than the old loop at every size: " in text
    probe, half = res["machine"]["gemm_gflops"], res["machine"]["bf16_gemm_gflops"]
    assert f"fp32 GEMM {probe:.0f} GFLOP/s" in text and f"(bf16 {half:.0f})" in text


def test_the_speed_probe_reports_rates_from_its_timings(monkeypatch):
    """With a clock that moves 5 ms between the two reads around each timed call, a 1024^3 GEMM is
    2 * 1024^3 / 0.005 s = 429.5 GFLOP/s and the gather of 2^18 rows of 32 floats (read + write)
    2 * 2^18 * 32 * 4 B / 0.005 s = 13.4 GB/s."""
    from occmodel.bench import machine as m

    ticks = iter(range(10 ** 6))
    monkeypatch.setattr(m.time, "perf_counter", lambda: next(ticks) * 0.005)  # two reads per timed call
    r = m.speed_probe(repeats=3)
    assert r["gemm_gflops"] == pytest.approx(2 * 1024 ** 3 / 0.005 / 1e9)
    assert r["bf16_gemm_gflops"] == pytest.approx(2 * 1024 ** 3 / 0.005 / 1e9)
    assert r["gather_gbs"] == pytest.approx(2 * (1 << 18) * 32 * 4 / 0.005 / 1e9)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message on a machine without CUDA")
@pytest.mark.parametrize("args", [["bench", "gpu"], ["bench", "model", "--device", "cuda", "--no-dense"],
                                  ["bench", "engine", "--device", "cuda"]])
def test_cuda_commands_without_a_gpu_fail_with_one_line(args, small_dataset):
    from typer.testing import CliRunner

    from occmodel.cli import app

    r = CliRunner().invoke(app, args + (["--data", str(small_dataset)] if args[1] != "engine" else []))
    assert r.exit_code == 2, r.output
    assert "Traceback" not in r.output and "cuda" in r.output.lower()
    assert len([ln for ln in r.output.splitlines() if ln.strip()]) == 1

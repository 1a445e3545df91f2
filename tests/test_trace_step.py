"""experiments/trace_step.py's arithmetic on made-up kernel events (the tracing itself needs a GPU)."""

from __future__ import annotations

import gzip
import json
import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "experiments"))
trace_step = pytest.importorskip("trace_step")


def _event(name, start, dur, stream="Stream #1"):
    return {"stream": stream, "name": name, "start_ns": float(start), "dur_ns": float(dur)}


def test_busy_time_counts_overlaps_once():
    events = [_event("a", 0, 10), _event("b", 5, 10, "Stream #2"), _event("c", 6, 2), _event("d", 20, 5)]
    assert trace_step.busy_ns(events) == 20.0  # [0, 15) and [20, 25)
    assert trace_step.busy_ns([]) == 0.0


def test_kinds_follow_xla_and_library_names():
    assert trace_step.kind("gemm_fusion_dot_104") == "Triton gemm"
    assert trace_step.kind("void potrf_cta_lower_batch<float, float, 16>(int)") == "cuBLAS/cuSOLVER"
    assert trace_step.kind("memcpy32_post") == "copy/memset"
    assert trace_step.kind("loop_add_fusion_12") == "loop_add_fusion"
    assert trace_step.kind("input_reduce_fusion") == "input_reduce_fusion"
    assert trace_step.kind("wrapped_transpose_1") == "other"


def test_summary_is_per_step_and_sums_to_the_events():
    events = [_event("gemm_fusion_dot_1", 1000 * i, 400) for i in range(4)]
    events += [_event("loop_add_fusion", 1000 * i + 200, 300, "Stream #2") for i in range(4)]
    r = trace_step.summarize(events, per=2, top=5)
    assert r["kernels_per_step"] == 4 and r["trace_lines"] == 2
    assert r["kernel_sum_ms_per_step"] == pytest.approx(4 * 700 / 2 / 1e6)
    assert r["busy_ms_per_step"] == pytest.approx(4 * 500 / 2 / 1e6)  # each pair spans [0, 500)
    assert r["traced_wall_ms_per_step"] == pytest.approx(3500 / 2 / 1e6)
    assert r["by_kind"]["Triton gemm"] == {"count_per_step": 2.0, "total_ms_per_step": pytest.approx(800 / 1e6)}
    assert [k["name"] for k in r["largest"]] == ["gemm_fusion_dot_1", "loop_add_fusion"]


def test_from_events_prints_every_program(tmp_path, capsys):
    path = tmp_path / "events.json.gz"
    with gzip.open(path, "wt") as f:
        json.dump({"chunk": [_event("memcpy32_post", 0, 1000)], "env": []}, f)
    assert trace_step.main(["--from-events", str(path), "--steps", "1"]) == 0
    out = capsys.readouterr().out
    assert "copy/memset" in out and "env      no GPU kernels" in out


def test_loop_copies_reads_each_while_body():
    hlo_kernels = pytest.importorskip("hlo_kernels")
    text = """HloModule m

%body.1 (p: (s32[], f32[4])) -> (s32[], f32[4]) {
  %p = (s32[], f32[4]) parameter(0)
  %a = f32[4]{0} get-tuple-element(%p), index=1
  %c1 = f32[4]{0} copy(%a)
  %c2 = f32[4]{0} copy(%c1)
  ROOT %t = (s32[], f32[4]) tuple(%i, %c2)
}

%cond.1 (p: (s32[], f32[4])) -> pred[] {
  ROOT %lt = pred[] compare(%i, %n), direction=LT
}

ENTRY %main.9 (x: f32[4]) -> f32[4] {
  %x = f32[4]{0} parameter(0)
  %w = (s32[], f32[4]) while(%init), condition=%cond.1, body=%body.1, backend_config={"known_trip_count":{"n":"4"}}
  %v = (s32[], f32[4]) while(%init), condition=%cond.1, body=%body.1
  ROOT %r = f32[4]{0} copy(%x)
}
"""
    assert hlo_kernels.loop_copies(text) == [
        {"holder": "main.9", "body": "body.1", "trips": 4, "copies_per_trip": 2},
        {"holder": "main.9", "body": "body.1", "trips": None, "copies_per_trip": 2}]


def test_longest_chain_follows_operands_and_skips_free_ops():
    hlo_kernels = pytest.importorskip("hlo_kernels")
    lines = """  %p = (f32[4], f32[4]) parameter(0)
  %a = f32[4]{0} get-tuple-element(%p), index=0
  %b = f32[4]{0} get-tuple-element(%p), index=1
  %f1 = f32[4]{0} fusion(%a), kind=kLoop, calls=%fused_1
  %side = f32[4]{0} fusion(%b), kind=kLoop, calls=%fused_2
  %bc = f32[4]{0} bitcast(%f1)
  %f2 = f32[4]{0} fusion(%bc, %side), kind=kLoop, calls=%fused_3, metadata={op_name="x"}
  %c = f32[4]{0} copy(%f2)
  ROOT %t = (f32[4], f32[4]) tuple(%c, %side)""".splitlines()
    # side runs beside f1, so the chain is f1 -> f2 -> copy; the bitcast and tuple launch nothing
    assert hlo_kernels.longest_chain(lines) == ["f1", "f2", "c"]

"""Segmentation latency: ONNX real-time and fast presets vs ONNX paper preset vs PyTorch eager, one process.

    python benchmarks/bench_segmentation.py [--frames 200] [--paper-frames 20] [--threads 2] [--json OUT]
    python benchmarks/bench_segmentation.py --sweep          # the measurement that chose the real-time preset

Batch 1, 256x256, fixed thread counts (onnxruntime intra-op threads and
torch.set_num_threads), warm-up first, median and p95 over the timed frames.
Rows:
  onnx realtime (network)   session.run only
  onnx realtime (wrapper)   SegmentationModel.segment on a uint8 frame: resize, normalise, run,
                            sigmoid, resize back, threshold, blob selection, contour
  onnx realtime mirrored    the same network exported with --mirror (test-time mirroring: two passes)
  torch eager realtime      model(x) under torch.no_grad()
  onnx fast / torch fast    a base-8 real-time network on the 4x pooled frame (the closed loop's preset)
  onnx fullres / torch ...  a base-8 network on the whole frame (no pooling: the lumen edge on the 256 grid)
  onnx paper / torch paper  the 31 M-parameter classic U-Net (fewer frames: it is ~100x slower on CPU)
Weights are random unless --checkpoint-realtime is given: latency does not depend on them.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from usseg.inference import SegmentationModel  # noqa: E402
from usseg.model import UNet, UNetConfig, count_flops, count_parameters, preset_config  # noqa: E402
from usseg.train.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from usseg.train.export import export_checkpoint, model_from_checkpoint  # noqa: E402


def timeit(fn, frames: int, warmup: int = 10) -> dict:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(frames):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    ts = np.array(ts)
    return {
        "median_ms": float(np.median(ts)),
        "p95_ms": float(np.percentile(ts, 95)),
        "mean_ms": float(ts.mean()),
        "frames": frames,
    }


def make_onnx(
    cfg: UNetConfig, tmp: Path, name: str, hw=(256, 256), checkpoint: Path | None = None, mirror: bool = False
) -> tuple[Path, UNet]:
    ck = tmp / f"{name}.pt"
    if checkpoint is not None:
        ckd = load_checkpoint(checkpoint)
        model = model_from_checkpoint(ckd)
        ck = checkpoint
    else:
        model = UNet(cfg).eval()
        save_checkpoint(
            ck,
            {
                "model": model.state_dict(),
                "model_config": cfg.to_dict(),
                "input_hw": list(hw),
                "preset": name,
                "pixel_spacing_mm": None,
            },
        )
    out = tmp / f"{name}{'_mirror' if mirror else ''}.onnx"
    export_checkpoint(ck, out, log=lambda s: None, mirror=mirror)
    return out, model.eval()


def bench_model(label, onnx_path, model, threads, frames, rows, wrapper=False, eager=True):
    sm = SegmentationModel(onnx_path, threads=threads, device="cpu", spin=True)
    h, w = sm.input_hw
    x = np.random.default_rng(0).random((1, 1, h, w), dtype=np.float32)
    r = timeit(lambda: sm.session.run(None, {"image": x}), frames)
    rows.append({"what": f"onnx {label} (network)", **r})
    if wrapper:
        frame = (np.random.default_rng(1).random((h, w)) * 255).astype(np.uint8)
        quiet = SegmentationModel(onnx_path, threads=threads, device="cpu", spin=False)
        rows.append({"what": f"onnx {label} (wrapper, spin off)", **timeit(lambda: quiet.segment(frame), frames)})
        rows.append({"what": f"onnx {label} (wrapper, spin on)", **timeit(lambda: sm.segment(frame), frames)})
    if eager:
        xt = torch.from_numpy(x)
        with torch.no_grad():
            rows.append({"what": f"torch eager {label}", **timeit(lambda: model(xt), frames)})


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--paper-frames", type=int, default=20)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--checkpoint-realtime", type=Path, default=None)
    p.add_argument("--sweep", action="store_true", help="time candidate real-time widths (network only)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        if args.sweep:
            for base in (4, 8, 12, 16):
                for stride in (1, 2, 4):
                    cfg = UNetConfig(base_channels=base, depth=4, groups=4, max_channels=256, input_stride=stride)
                    path, model = make_onnx(cfg, tmp, f"b{base}s{stride}")
                    sm = SegmentationModel(path, threads=args.threads, device="cpu", spin=True)
                    x = np.random.default_rng(0).random((1, 1, 256, 256), dtype=np.float32)
                    r = timeit(lambda sm=sm, x=x: sm.session.run(None, {"image": x}), args.frames)
                    rows.append(
                        {
                            "what": f"onnx base {base} stride {stride}",
                            "params": count_parameters(model),
                            "gflops": count_flops(model) / 1e9,
                            **r,
                        }
                    )
                    print(
                        f"{rows[-1]['what']:<28} {rows[-1]['params'] / 1e6:6.2f} M params {rows[-1]['gflops']:6.2f} GFLOPs "
                        f"median {r['median_ms']:6.2f} ms  p95 {r['p95_ms']:6.2f} ms",
                        flush=True,
                    )
        else:
            rt_cfg, paper_cfg = preset_config("realtime"), preset_config("paper")
            rt_path, rt_model = make_onnx(rt_cfg, tmp, "realtime", checkpoint=args.checkpoint_realtime)
            bench_model("realtime", rt_path, rt_model, args.threads, args.frames, rows, wrapper=True)
            rt_mirror, _ = make_onnx(rt_cfg, tmp, "realtime", checkpoint=args.checkpoint_realtime, mirror=True)
            bench_model("realtime mirrored", rt_mirror, rt_model, args.threads, args.frames, rows, True, eager=False)
            others = {}
            for name in ("fast", "fullres"):
                path, others[name] = make_onnx(preset_config(name), tmp, name)
                bench_model(name, path, others[name], args.threads, args.frames, rows, wrapper=True)
            pp_path, pp_model = make_onnx(paper_cfg, tmp, "paper")
            bench_model("paper", pp_path, pp_model, args.threads, args.paper_frames, rows)
            info = {
                n: {"params": count_parameters(m), "gflops": count_flops(m) / 1e9}
                for n, m in {"realtime": rt_model, **others, "paper": pp_model}.items()
            }
            print(f"batch 1, 256x256, {args.threads} threads, cpu_count {os.cpu_count()}")
            for n, v in info.items():
                print(f"  preset {n:<9} {v['params'] / 1e6:6.2f} M parameters, {v['gflops']:6.2f} GFLOPs per frame")
            print(f"{'':<34} {'median ms':>10} {'p95 ms':>9} {'frames':>7}")
            for r in rows:
                print(f"{r['what']:<34} {r['median_ms']:>10.2f} {r['p95_ms']:>9.2f} {r['frames']:>7}")
            rows.append({"presets": info})
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Throughput of the TSM action model: forward clips/s on CPU, training and inference clips/s on CUDA.

Usage: ``python benchmarks/bench_action.py [--segments 8] [--size 224] [--iters 5] [--cuda-batch 32]
[--threads N] [--json PATH]`` (``--smoke``: 2 segments of 32 x 32, one timed run, a 12-frame video).

What it measures, each against a baseline run in the same process:
- CPU forward (inference) clips/s of 8 x 224 x 224 clips (best of ``--iters``), TSM vs the same
  ResNet-50 without the shift (a TSN baseline), timed alternately: the ratio is the cost of the shift.
- The temporal shift alone on layer1's input (segments x 256 x size/4 x size/4), the one-pass
  ``temporal_shift`` vs the reference's ``zeros_like`` + 3 copies (checked equal), alternately, best of
  20 x ``--iters`` (a few ms each: load from other jobs on a shared machine needs many tries to miss).
- Data clips/s of one loader process (decode a 4 s, 12 fps, 240 px-high webm like SSv2's, sample 8
  segments, 3-crop) vs the CPU model's 3-crop test rate: how many DataLoader workers keep the model fed.
- On CUDA (when present): training clips/s (SGD step, fp16 mixed precision vs fp32) and inference clips/s
  (fp16 autocast vs fp32).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from _common import Report, make_parser

if TYPE_CHECKING:  # torch is imported where it runs, after the arguments, so --help is quick
    import torch

    from v2c_data.action.model import TSM


def plain_resnet(model: TSM) -> TSM:
    """The same network with every shift removed (TSN): the baseline of the shift's cost."""
    from v2c_data.action.model import TemporalShift

    for layer in (model.base_model.layer1, model.base_model.layer2, model.base_model.layer3,
                  model.base_model.layer4):
        for block in layer:
            if isinstance(block.conv1, TemporalShift):
                block.conv1 = block.conv1.net
    return model


def clips_per_s(step, clips_per_step: int, iters: int, sync=lambda: None) -> float:
    """Run ``step`` once to warm up, then ``iters`` times; clips per second of the timed runs."""
    step()
    sync()
    start = time.perf_counter()
    for _ in range(iters):
        step()
    sync()
    return clips_per_step * iters / (time.perf_counter() - start)


def bench_cpu_forward(segments: int, size: int, iters: int) -> dict[str, float]:
    """Best-of-``iters`` forward clips/s, TSM and TSN timed alternately so that load from other jobs on a
    shared machine hits both alike."""
    import torch

    from v2c_data.action.model import TSM

    clips = torch.randn(1, segments, 3, size, size)
    models = {"tsm": TSM(segments).eval(), "tsn_baseline": plain_resnet(TSM(segments)).eval()}
    best = dict.fromkeys(models, float("inf"))
    with torch.inference_mode():
        for model in models.values():
            model(clips)  # warm-up
        for _ in range(iters):
            for name, model in models.items():
                start = time.perf_counter()
                model(clips)
                best[name] = min(best[name], time.perf_counter() - start)
    return {name: 1.0 / seconds for name, seconds in best.items()}


def reference_shift(x: torch.Tensor, num_segments: int, fold_div: int = 8) -> torch.Tensor:
    """The TSM reference's shift (``zeros_like``, then three slice copies): the baseline of ours."""
    import torch

    frames, channels, height, width = x.shape
    clips = x.view(frames // num_segments, num_segments, channels, height, width)
    fold = channels // fold_div
    out = torch.zeros_like(clips)
    out[:, :-1, :fold] = clips[:, 1:, :fold]
    out[:, 1:, fold : 2 * fold] = clips[:, :-1, fold : 2 * fold]
    out[:, :, 2 * fold :] = clips[:, :, 2 * fold :]
    return out.view(frames, channels, height, width)


def bench_shift(segments: int, size: int, iters: int) -> dict[str, float]:
    """Best-of-``20 * iters`` milliseconds of one shift of layer1's input, ours and the reference's alternately."""
    import torch

    from v2c_data.action.model import temporal_shift

    x = torch.randn(segments, 256, size // 4, size // 4)
    shifts = {"ours": temporal_shift, "reference": reference_shift}
    if not torch.equal(temporal_shift(x, segments), reference_shift(x, segments)):
        raise SystemExit("temporal_shift differs from the reference shift")
    best = dict.fromkeys(shifts, float("inf"))
    for _ in range(20 * iters):
        for name, shift in shifts.items():
            start = time.perf_counter()
            shift(x, segments)
            best[name] = min(best[name], time.perf_counter() - start)
    return {name: 1e3 * seconds for name, seconds in best.items()}


def synthetic_ssv2_frames(rng: np.random.Generator, num_frames: int = 48) -> np.ndarray:
    """An SSv2-like clip: 4 s at 12 fps, 240 x 427, a smooth textured scene with a moving hand-sized blob."""
    yy, xx = np.mgrid[0:240, 0:427]
    scene = np.stack([(xx * 0.5) % 256, (yy * 0.9) % 256, ((xx + yy) * 0.3) % 256], axis=-1).astype(np.int16)
    frames = np.empty((num_frames, 240, 427, 3), dtype=np.uint8)
    for t in range(num_frames):
        frame = scene + rng.integers(-8, 9, scene.shape, dtype=np.int16)
        frame[80:160, 40 + 6 * t : 120 + 6 * t] = (30, 90, 200)
        frames[t] = np.clip(frame, 0, 255)
    return frames


def bench_data(segments: int, size: int, iters: int, num_frames: int = 48) -> float:
    """Clips/s of one loader process reading a test item (decode, sample, 3 crops) of an SSv2-like webm."""
    from v2c_data.action.data import ExportClips
    from v2c_data.video import write_video

    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        frames = synthetic_ssv2_frames(rng, num_frames)
        path = write_video(Path(tmp) / "clip.webm", frames, fps=12)
        dataset = ExportClips([str(path)], [0], num_segments=segments, crop_size=size, train=False, num_crops=3)

        def read() -> None:
            views, _, _, error = dataset[0]
            if views is None:
                raise SystemExit(f"the loader could not read its own test video: {error}")

        return clips_per_s(read, 1, iters)


def bench_cuda(segments: int, size: int, iters: int, batch: int) -> dict[str, float]:
    import torch

    from v2c_data.action.model import TSM

    device = torch.device("cuda")
    sync = torch.cuda.synchronize
    torch.backends.cudnn.benchmark = True
    model = TSM(segments).to(device).to(memory_format=torch.channels_last)
    optimizer = torch.optim.SGD(model.parameters(), lr=0.01, momentum=0.9, weight_decay=5e-4)
    clips = torch.randn(batch, segments, 3, size, size, device=device)
    labels = torch.randint(0, 10, (batch,), device=device)
    results = {}
    for amp in (False, True):
        scaler = torch.amp.GradScaler("cuda", enabled=amp)

        def train_step(amp=amp, scaler=scaler):
            with torch.autocast("cuda", dtype=torch.float16, enabled=amp):
                loss = torch.nn.functional.cross_entropy(model(clips), labels)
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.unscale_(optimizer)
            torch.nn.utils.clip_grad_norm_(model.parameters(), 20.0)
            scaler.step(optimizer)
            scaler.update()

        model.train()
        results[f"train_{'amp' if amp else 'fp32'}"] = clips_per_s(train_step, batch, iters, sync)
        model.eval()
        with torch.inference_mode(), torch.autocast("cuda", dtype=torch.float16, enabled=amp):
            results[f"infer_{'amp' if amp else 'fp32'}"] = clips_per_s(lambda: model(clips), batch, iters, sync)
    return results


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--segments", type=int, default=8, help="frames per clip")
    parser.add_argument("--size", type=int, default=224, help="crop size in pixels")
    parser.add_argument("--iters", type=int, default=5, help="Timed runs (after one warm-up) per CPU figure.")
    parser.add_argument("--cuda-iters", type=int, default=10, help="timed steps per CUDA figure")
    parser.add_argument("--cuda-batch", type=int, default=32, help="clips per CUDA step")
    parser.add_argument("--threads", type=int, help="CPU threads for torch (default: torch's choice).")
    args = parser.parse_args()
    import torch  # after the arguments, so --help is quick

    video_frames = 48
    if args.smoke:
        args.segments, args.size, args.iters, args.cuda_iters, args.cuda_batch = 2, 32, 1, 1, 2
        video_frames = 12
    report = Report("action", args)
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads, clips of {args.segments} x "
          f"{args.size} x {args.size}")
    cpu = bench_cpu_forward(args.segments, args.size, args.iters)
    threads = torch.get_num_threads()
    report.add(f"CPU forward, TSM, {threads} thread{'s' * (threads > 1)}", cpu["tsm"], "clips/s",
               baseline=cpu["tsn_baseline"], baseline_name="same ResNet-50 without the shift (TSN)")  # fmt: skip
    shift = bench_shift(args.segments, args.size, args.iters)
    report.add("temporal shift alone (layer1 input)", shift["ours"], "ms", baseline=shift["reference"],
               baseline_name="zeros_like + 3 copies")  # fmt: skip
    data = bench_data(args.segments, args.size, args.iters, video_frames)
    report.add("data: decode + sample + 3 crops, 1 process", data, "clips/s", baseline=cpu["tsm"] / 3,
               baseline_name="CPU TSM 3-crop test rate")  # fmt: skip
    if not torch.cuda.is_available():
        print("CUDA: not available here; training/inference GPU figures not measured")
    else:
        gpu = bench_cuda(args.segments, args.size, args.cuda_iters, args.cuda_batch)
        device = f"CUDA {torch.cuda.get_device_name()}, batch {args.cuda_batch}"
        report.add(f"{device}: train AMP", gpu["train_amp"], "clips/s", baseline=gpu["train_fp32"],
                   baseline_name="train fp32")  # fmt: skip
        report.add(f"{device}: infer AMP", gpu["infer_amp"], "clips/s", baseline=gpu["infer_fp32"],
                   baseline_name="infer fp32")  # fmt: skip
        report.add("loader processes to feed AMP training", gpu["train_amp"] / data, "processes")
    report.finish()


if __name__ == "__main__":
    main()

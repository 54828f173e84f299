"""``v2c predict`` per-clip cost by stage: decode, keyframes, detection, tracking, selection, crops, naming.

On the bundled sample's videos (SSv2-like: 240 px, 12 fps, 30 frames), per clip, mean over ``--clips``
clips, the stages of :func:`v2c_data.pipeline.predict.analyse_clip` as its workers run them (the same functions,
on one thread: FFmpeg's decoder and swscale on one thread, OpenCV's ``setNumThreads(1)``), in CPU seconds of
this process, for two detectors:

- ``motion``: the offline frame-difference detector;
- ``zero-shot``: :class:`~v2c_data.pipeline.detect_zero_shot.ZeroShotDetector` on a *tiny random* OWLv2
  (one layer, 32 px input, built here from a config). Its cost is the transformers code path (processor,
  batching, post-processing), not a real model's: real OWLv2/Grounding DINO cost far more per frame.

The stages: ``decode pass`` (the one streaming pass, :func:`v2c_data.pipeline.analyse._decode`: every frame
decoded, the 12 fps slots converted to BGR, gray and scored for keyframes, and downscaled for the motion
detector), ``detection`` (every analysis frame, as by default), ``tracking``, ``sharpness`` (B(o) of the object
boxes), ``selection``, ``crops`` (cut and written as JPEG) and ``naming`` (the CLIP namer on the selected crops,
a tiny random CLIP: same caveat). Every figure is compared with a plain PyAV decode of the same clip on one
thread in this run (ratio = stage / decode). The end-to-end ``analyse_clip`` per clip (all of stage 1, crops
written) is reported too.

``--detector hands`` (real MediaPipe weights) is timed on real footage instead, Debian opencv-doc's
``cup.mp4`` and ``box.mp4``, per analysis frame against their decode (:func:`hands_on_real_footage`).

    .venv/bin/python benchmarks/bench_predict.py [--clips 16]
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import Report, make_parser  # noqa: E402

from v2c_data.pipeline import analyse  # noqa: E402
from v2c_data.pipeline.detect import load_detector  # noqa: E402
from v2c_data.pipeline.keyframes import DEFAULT_TAU, DEFAULT_TOP_M, keyframes_of  # noqa: E402
from v2c_data.pipeline.predict import ClipTask, PredictSettings, analyse_clip  # noqa: E402
from v2c_data.pipeline.select import SelectionParams, select, with_blur  # noqa: E402
from v2c_data.pipeline.track import DEFAULT_MAX_GAP, DEFAULT_MIN_IOU, DEFAULT_STITCH_GAP, track  # noqa: E402
from v2c_data.sample import write_sample  # noqa: E402
from v2c_data.video import write_jpeg  # noqa: E402

WORDS = ["hand", "object", "apple", "cup", "bottle", "box", "spoon", "a", "photo", "of", "."]


def _clip_tokenizer(max_length: int):
    from transformers import CLIPTokenizerFast

    tokens = ["!", "<|startoftext|>", "<|endoftext|>", *"abcdefghijklmnopqrstuvwxyz.", *(w + "</w>" for w in WORDS)]
    vocab = {t: i for i, t in enumerate(tokens)}
    return CLIPTokenizerFast(vocab=vocab, merges=[], pad_token="!", model_max_length=max_length)


def tiny_owlv2(path: Path) -> Path:
    """A one-layer OWLv2 with random weights and its processor, saved to ``path``."""
    import torch
    from transformers import Owlv2Config, Owlv2ForObjectDetection, Owlv2ImageProcessor, Owlv2Processor

    tokenizer = _clip_tokenizer(16)
    layers = {"hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2}
    config = Owlv2Config(text_config={**layers, "vocab_size": len(tokenizer), "max_position_embeddings": 16,
                                      "bos_token_id": 1, "eos_token_id": 2, "pad_token_id": 0},
                         vision_config={**layers, "image_size": 32, "patch_size": 8}, projection_dim=16)  # fmt: skip
    torch.manual_seed(0)
    Owlv2ForObjectDetection(config).save_pretrained(path)
    Owlv2Processor(image_processor=Owlv2ImageProcessor(size={"height": 32, "width": 32}),
                   tokenizer=tokenizer).save_pretrained(path)  # fmt: skip
    return path


def tiny_clip(path: Path) -> Path:
    """A one-layer CLIP with random weights and its processor (for the CLIP namer), saved to ``path``."""
    import torch
    from transformers import CLIPConfig, CLIPImageProcessor, CLIPModel, CLIPProcessor

    tokenizer = _clip_tokenizer(64)  # characters: "a photo of a pressure cooker." is long
    layers = {"hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2}
    config = CLIPConfig(text_config={**layers, "vocab_size": len(tokenizer), "max_position_embeddings": 64,
                                     "bos_token_id": 1, "eos_token_id": 2, "pad_token_id": 0},
                        vision_config={**layers, "image_size": 32, "patch_size": 8}, projection_dim=16)  # fmt: skip
    torch.manual_seed(0)
    CLIPModel(config).save_pretrained(path)
    image_processor = CLIPImageProcessor(size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32})
    CLIPProcessor(image_processor=image_processor, tokenizer=tokenizer).save_pretrained(path)
    return path


STAGES = ("decode", "decode pass", "detection", "tracking", "sharpness", "selection", "crops", "naming")


def plain_decode(path: Path) -> int:
    """The baseline: PyAV decodes every frame of ``path`` on one thread (as a busy worker's reader), nothing else."""
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.codec_context.thread_count = 1
        return sum(1 for _ in container.decode(stream))


def stage_costs(paths: list[Path], spec: str, namer, media: Path) -> dict[str, float]:
    """Mean CPU seconds per clip of each stage over ``paths``, the stages of ``analyse_clip`` one by one."""
    settings = PredictSettings(detector=spec)
    clip_detector = load_detector(spec)
    totals = dict.fromkeys(STAGES, 0.0)
    for path in paths:
        detector = clip_detector.for_clip(path.stem) if hasattr(clip_detector, "for_clip") else clip_detector
        plain_decode(path)  # untimed: the file in the page cache and FFmpeg's first-use costs paid, for both passes
        clock = time.process_time()
        plain_decode(path)
        totals["decode"] += (now := time.process_time()) - clock
        decoded = analyse._decode(str(path), settings, threads=False,
                                  detection_size=getattr(detector, "detection_size", None))  # fmt: skip
        totals["decode pass"] += (clock := time.process_time()) - now
        indices = decoded.positions(decoded.keyframes)
        hint = {"keyframes": indices} if getattr(detector, "uses_keyframes", False) else {}
        if decoded.downscaled is not None:
            hint["downscaled"] = decoded.downscaled
        boxes = detector.detect(decoded.frames, np.arange(len(decoded.frames)), path.stem, **hint)
        totals["detection"] += (now := time.process_time()) - clock
        tracks = track(boxes, DEFAULT_MIN_IOU, DEFAULT_MAX_GAP, DEFAULT_STITCH_GAP, decoded.frames)
        totals["tracking"] += (clock := time.process_time()) - now
        tracks = with_blur(tracks, decoded.gray, objects_only=True)
        totals["sharpness"] += (now := time.process_time()) - clock
        selection = select(tracks, SelectionParams(), np.isin(tracks.frame_index, indices))
        totals["selection"] += (clock := time.process_time()) - now
        chosen = [c for c in (selection.object, selection.target) if c is not None]
        task = ClipTask(path.stem, str(path), str(media), f"stages/{path.stem}")
        sources = analyse._source_frames(task, decoded, {c.frame_index for c in chosen})
        crops = []
        for key, choice in zip(("object", "target"), chosen, strict=False):
            crop = analyse._crop(sources.get(choice.frame_index), choice.xyxy)
            if crop is not None:
                write_jpeg(media / f"{task.crop_prefix}-{key}-t{choice.frame_index}.jpg", crop)
                crops.append(crop)
        totals["crops"] += (now := time.process_time()) - clock
        namer.name_crops(crops)
        totals["naming"] += time.process_time() - now
    return {stage: seconds / len(paths) for stage, seconds in totals.items()}


def end_to_end(paths: list[Path], spec: str, media: Path) -> float:
    """Mean CPU seconds per clip of ``analyse_clip`` as a busy worker runs it (decoder on one thread)."""
    settings = PredictSettings(detector=spec)
    started = time.process_time()
    for path in paths:
        analyse_clip(ClipTask(path.stem, str(path), str(media), f"bench/{path.stem}", decode_threads=False), settings)
    return (time.process_time() - started) / len(paths)


def hands_on_real_footage(report: Report, smoke: bool, root: Path) -> None:
    """``--detector hands`` on Debian opencv-doc's real clips (``cup.mp4``, ``box.mp4``; 640x480), ms per
    analysis frame against decoding them: the frames predict analyses (12 fps slots, short side 240), the
    MediaPipe hand model alone on every frame (``stride=1,objects=none``), and the detector as predict runs
    it (hands on every ``stride``-th frame and the keyframes, the held object segmented there, boxes
    interpolated between). Skipped with a note when mediapipe or the clips are missing."""
    from v2c_data.pipeline import detect_hands
    from v2c_data.pipeline.keyframes import KEYFRAME_FPS, WORKING_SHORT_SIDE
    from v2c_data.testing import opencv_doc_clip
    from v2c_data.video import VideoReader

    names = ["cup.mp4"] if smoke else ["cup.mp4", "box.mp4"]
    clips = [opencv_doc_clip(name, root / "opencv-doc") for name in names]
    if not detect_hands.available() or None in clips:
        print("hands: skipped (needs mediapipe and Debian opencv-doc's clips: make test installs both)")
        return
    decode = decoded = frames_done = 0.0
    costs = {"hand model, every frame": "hands:stride=1,objects=none", "hands detector (default)": "hands"}
    if smoke:
        costs = {name: spec + ("," if ":" in spec else ":") + "model=lite" for name, spec in costs.items()}
    seconds = dict.fromkeys(costs, 0.0)
    for path in clips:
        started = time.perf_counter()
        with VideoReader(str(path)) as reader:
            frames = [f for _, f in reader.frames(sample_fps=KEYFRAME_FPS, short_side=WORKING_SHORT_SIDE)]
        decode += time.perf_counter() - started
        decoded += len(frames)
        frames = np.stack(frames[:24] if smoke else frames)
        frames_done += len(frames)
        keyframes = keyframes_of(frames, DEFAULT_TAU, DEFAULT_TOP_M).indices
        for name, spec in costs.items():
            detector = load_detector(spec)
            started = time.perf_counter()
            detector.detect(frames, np.arange(len(frames)), path.stem, keyframes=keyframes)
            seconds[name] += time.perf_counter() - started
    per_frame = decode / decoded * 1000
    report.add("hands (real clips): decode", per_frame, unit="ms/frame", baseline=per_frame, baseline_name="decode",
               note=f"{int(decoded)} analysis frames of {', '.join(names)}")  # fmt: skip
    for name, total in seconds.items():
        report.add(f"hands (real clips): {name}", total / frames_done * 1000, unit="ms/frame", baseline=per_frame,
                   baseline_name="decode", note=costs[name])  # fmt: skip


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--clips", type=int, default=16)
    args = parser.parse_args()
    if args.smoke:
        args.clips = 1
    from v2c_data.pipeline.vlm import ClipNamer

    report = Report("predict", args)
    import cv2

    cv2.setNumThreads(1)  # as predict's workers (v2c_data.run)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        sample = write_sample(root / "sample", num_train=args.clips, num_validation=0, num_test=0)
        paths = sorted(sample.videos.glob("*.webm"))[: args.clips]
        namer = ClipNamer(str(tiny_clip(root / "tiny-clip")))
        owl = tiny_owlv2(root / "tiny-owlv2")
        detectors = {"motion": "motion", "zero-shot": f"zero-shot:{owl}"}
        for name, spec in detectors.items():
            if not args.smoke:
                stage_costs(paths[:1], spec, namer, root / "media")  # loads the models, warms caches
            costs = stage_costs(paths, spec, namer, root / "media")
            for stage, seconds in costs.items():
                report.add(f"{name}: {stage}", seconds * 1000, unit="CPU ms/clip", baseline=costs["decode"] * 1000,
                           baseline_name="plain decode, one thread")  # fmt: skip
            total = end_to_end(paths, spec, root / "media")
            report.add(f"{name}: analyse_clip (stage 1, all)", total * 1000, unit="CPU ms/clip",
                       baseline=costs["decode"] * 1000, baseline_name="plain decode, one thread",
                       note="tiny random models" if name != "motion" else "all but naming")  # fmt: skip
        hands_on_real_footage(report, args.smoke, root)
    report.finish()


if __name__ == "__main__":
    main()

"""The zero-shot detector on tiny random Grounding DINO and OWLv2 models built from configs, offline:
real processors and forward passes, box mapping through resize and padding, hands vs objects, contact."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from v2c_data.pipeline.detect import DetectorError, load_detector
from v2c_data.pipeline.detect_zero_shot import (
    MAX_HANDS,
    MAX_OBJECTS,
    ZeroShotDetector,
    parse_spec,
    with_contact,
)
from v2c_data.pipeline.tracks import Tracks

pytest.importorskip("transformers")

WORDS = ["hand", "object", "apple", "cup", "bottle", "box", "spoon", "."]
PROMPTS = ("apple", "cup")


def tiny_owlv2(path: Path) -> Path:
    """OWLv2 with a one-layer CLIP text and vision tower (32 px, 8 px patches: 16 queries)."""
    import torch
    from transformers import (
        CLIPTokenizerFast,
        Owlv2Config,
        Owlv2ForObjectDetection,
        Owlv2ImageProcessor,
        Owlv2Processor,
    )

    path.mkdir(parents=True, exist_ok=True)
    # id 0 is the padding "!", as in CLIP's vocabulary: OWL masks out queries that start with id 0
    tokens = ["!", "<|startoftext|>", "<|endoftext|>", *"abcdefghijklmnopqrstuvwxyz.", *(w + "</w>" for w in WORDS)]
    tokenizer = CLIPTokenizerFast(vocab={token: i for i, token in enumerate(tokens)}, merges=[], pad_token="!",
                                  model_max_length=16)  # fmt: skip
    layers = {"hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2}
    config = Owlv2Config(
        text_config={**layers, "vocab_size": len(tokens), "max_position_embeddings": 16, "bos_token_id": 1,
                     "eos_token_id": 2, "pad_token_id": 0},  # fmt: skip
        vision_config={**layers, "image_size": 32, "patch_size": 8},
        projection_dim=16,
    )
    torch.manual_seed(0)
    Owlv2ForObjectDetection(config).save_pretrained(path)
    Owlv2Processor(image_processor=Owlv2ImageProcessor(size={"height": 32, "width": 32}),
                   tokenizer=tokenizer).save_pretrained(path)  # fmt: skip
    return path


def tiny_grounding_dino(path: Path) -> Path:
    """Grounding DINO with a two-stage Swin backbone, a one-layer BERT and 20 queries."""
    import torch
    from transformers import (
        BertConfig,
        BertTokenizerFast,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        GroundingDinoImageProcessor,
        GroundingDinoProcessor,
        SwinConfig,
    )

    path.mkdir(parents=True, exist_ok=True)
    (path / "vocab.txt").write_text("\n".join(["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", *WORDS]) + "\n")
    tokenizer = BertTokenizerFast(vocab_file=str(path / "vocab.txt"))
    config = GroundingDinoConfig(
        backbone_config=SwinConfig(image_size=32, patch_size=4, embed_dim=8, depths=[1, 1], num_heads=[1, 1],
                                   window_size=2, out_features=["stage1", "stage2"]),  # fmt: skip
        text_config=BertConfig(vocab_size=len(WORDS) + 5, hidden_size=32, intermediate_size=32, num_hidden_layers=1,
                               num_attention_heads=2, max_position_embeddings=64),  # fmt: skip
        d_model=32, encoder_layers=1, decoder_layers=2, encoder_ffn_dim=32, decoder_ffn_dim=32, fusion_ffn_dim=32,
        encoder_attention_heads=2, decoder_attention_heads=2, num_queries=20, num_feature_levels=2,
        encoder_n_points=2, decoder_n_points=2, max_text_len=32, use_timm_backbone=False,
        use_pretrained_backbone=False, backbone=None,
    )  # fmt: skip
    torch.manual_seed(0)
    GroundingDinoForObjectDetection(config).save_pretrained(path)
    image_processor = GroundingDinoImageProcessor(size={"shortest_edge": 32, "longest_edge": 64})
    GroundingDinoProcessor(image_processor=image_processor, tokenizer=tokenizer).save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("zero-shot")
    return {"owlv2": tiny_owlv2(root / "owlv2"), "grounding-dino": tiny_grounding_dino(root / "grounding-dino")}


FAMILIES = [pytest.param("owlv2", 16, id="owlv2"), pytest.param("grounding-dino", 20, id="grounding-dino")]


def clip_frames(num_frames: int = 5, height: int = 48, width: int = 80) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 255, (num_frames, height, width, 3), dtype=np.uint8)


@pytest.mark.parametrize(("family", "queries"), FAMILIES)
def test_raw_scores_have_one_column_per_prompt(tiny_models, family, queries):
    detector = ZeroShotDetector(str(tiny_models[family]), objects=PROMPTS, device="cpu")
    frames = clip_frames(3)
    scores, boxes = detector.raw_scores([f[..., ::-1] for f in frames])
    assert detector.model_type == family
    assert scores.shape == (3, queries, 1 + len(PROMPTS)) and boxes.shape == (3, queries, 4)
    assert ((scores >= 0) & (scores <= 1)).all()


@pytest.mark.parametrize(("family", "queries"), FAMILIES)
def test_detect_returns_hands_and_objects_in_frame_pixels(tiny_models, family, queries):
    detector = ZeroShotDetector(str(tiny_models[family]), hand_threshold=0.0, object_threshold=0.0,
                                objects=PROMPTS, batch_size=2)  # fmt: skip
    frames = clip_frames(5)
    tracks = detector.detect(frames, np.array([0, 2, 3, 4]), "self:abc")
    assert isinstance(tracks, Tracks) and len(tracks) > 0
    assert set(tracks.frame_index.tolist()) <= {0, 2, 3, 4}
    assert (tracks.track_id == -1).all()  # unlinked: the tracker links them
    assert (tracks.xyxy[:, [0, 2]] >= 0).all() and (tracks.xyxy[:, [0, 2]] <= 80).all()
    assert (tracks.xyxy[:, [1, 3]] >= 0).all() and (tracks.xyxy[:, [1, 3]] <= 48).all()
    assert ((tracks.label == "hand") == tracks.is_hand).all()  # the hand prompt makes hands, the rest objects
    assert set(tracks.label[tracks.is_object].tolist()) <= set(PROMPTS)
    assert set(tracks.contact[tracks.is_hand].tolist()) <= {"none", "portable", "stationary"}
    assert all(c is None for c in tracks.contact[tracks.is_object])
    for frame in np.unique(tracks.frame_index):
        here = tracks[tracks.frame_index == frame]
        assert here.num_hands <= MAX_HANDS and here.num_objects <= MAX_OBJECTS
    # batching does not change the boxes
    one_by_one = ZeroShotDetector(str(tiny_models[family]), hand_threshold=0.0, object_threshold=0.0,
                                  objects=PROMPTS, batch_size=1)  # fmt: skip
    one_by_one = one_by_one.detect(frames, np.array([0, 2, 3, 4]), "self:abc")
    np.testing.assert_allclose(one_by_one.xyxy, tracks.xyxy, atol=1e-3)
    assert one_by_one.kind.tolist() == tracks.kind.tolist()


@pytest.mark.parametrize(("family", "queries"), FAMILIES)
def test_thresholds_are_per_class(tiny_models, family, queries):
    frames = clip_frames(2)
    scores, _ = ZeroShotDetector(str(tiny_models[family]), objects=PROMPTS).raw_scores([f[..., ::-1] for f in frames])
    hand_best = scores[..., 0] >= scores[..., 1:].max(-1)
    cut = float(np.median(scores.max(-1)[hand_best])) if hand_best.any() else 0.0
    strict = ZeroShotDetector(str(tiny_models[family]), hand_threshold=cut, object_threshold=0.0, objects=PROMPTS)
    loose = ZeroShotDetector(str(tiny_models[family]), hand_threshold=0.0, object_threshold=0.0, objects=PROMPTS)
    strict_tracks, loose_tracks = strict.detect(frames, np.arange(2), "c"), loose.detect(frames, np.arange(2), "c")
    assert (strict_tracks.score[strict_tracks.is_hand] > cut).all()
    assert strict_tracks.num_hands <= loose_tracks.num_hands
    none = ZeroShotDetector(str(tiny_models[family]), hand_threshold=1.0, object_threshold=1.0, objects=PROMPTS)
    assert len(none.detect(frames, np.arange(2), "c")) == 0


def _white_box_in_model_input(detector: ZeroShotDetector, frame_rgb: np.ndarray) -> tuple[np.ndarray, tuple]:
    """The white rectangle of ``frame_rgb`` as the model sees it: (cx, cy, w, h) normalised by what the
    model's boxes are relative to, found in the processor's own pixel_values."""
    processor = detector._processor
    inputs = processor(images=[frame_rgb], text=[detector._text_inputs()[0]], return_tensors="pt")
    pixels = inputs["pixel_values"][0].numpy()
    mean = np.asarray(processor.image_processor.image_mean)[:, None, None]
    std = np.asarray(processor.image_processor.image_std)[:, None, None]
    image = (pixels * std + mean).mean(0)  # back to [0, 1] gray
    ys, xs = np.nonzero(image > 0.8)
    if detector.model_type == "owlv2":  # padded to a square, then resized: relative to the whole input
        ref_h, ref_w = image.shape
    else:  # relative to the resized image, not the batch padding
        mask = inputs["pixel_mask"][0].numpy()
        ref_h, ref_w = int(mask.any(1).sum()), int(mask.any(0).sum())
    x1, x2, y1, y2 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    return np.array([(x1 + x2) / 2 / ref_w, (y1 + y2) / 2 / ref_h, (x2 - x1) / ref_w, (y2 - y1) / ref_h]), image.shape


@pytest.mark.parametrize(("family", "queries"), FAMILIES)
def test_a_known_box_maps_back_through_resize_and_padding(tiny_models, family, queries):
    detector = ZeroShotDetector(str(tiny_models[family]), objects=PROMPTS)
    detector.setup()
    frame = np.zeros((48, 80, 3), np.uint8)
    frame[12:36, 20:60] = 255  # x 20..60, y 12..36 in the frame's pixels
    box, input_shape = _white_box_in_model_input(detector, frame)
    if family == "owlv2":
        assert input_shape == (32, 32)  # 80x48 padded to 80x80 (bottom), then resized to 32x32
    mapped = detector.to_pixels(box, 48, 80)[0]
    model_pixel = 80 / min(input_shape)  # one pixel of the model input, in frame pixels
    np.testing.assert_allclose(mapped, [20, 12, 60, 36], atol=1.5 * model_pixel)


@pytest.mark.parametrize(("family", "queries"), FAMILIES)
def test_box_mapping_agrees_with_the_processors_post_processing(tiny_models, family, queries):
    import torch

    detector = ZeroShotDetector(str(tiny_models[family]), objects=PROMPTS)
    detector.setup()
    frame = clip_frames(1, 40, 90)[0]
    text, _ = detector._text_inputs()
    inputs = detector._processor(images=[frame], text=[text], return_tensors="pt")
    with torch.inference_mode():
        outputs = detector._model(**inputs)
    if family == "owlv2":
        official = detector._processor.post_process_grounded_object_detection(outputs, threshold=0.0,
                                                                              target_sizes=[(40, 90)])  # fmt: skip
    else:
        official = detector._processor.post_process_grounded_object_detection(
            outputs, inputs["input_ids"], threshold=0.0, text_threshold=0.0, target_sizes=[(40, 90)])
    ours = detector.to_pixels(outputs.pred_boxes[0].numpy(), 40, 90)
    expected = official[0]["boxes"].numpy().copy()
    expected[:, [0, 2]] = expected[:, [0, 2]].clip(0, 90)
    expected[:, [1, 3]] = expected[:, [1, 3]].clip(0, 40)
    assert len(expected) == queries
    np.testing.assert_allclose(ours, expected, atol=1e-3)


def test_contact_from_overlap_over_time():
    hand = [20, 20, 40, 40]
    rows = [  # frame, box, kind: a hand carries an object over frames 0-2, then rests on a still box
        (0, hand, "hand"), (0, [30, 30, 50, 50], "object"),
        (1, hand, "hand"), (1, [34, 26, 54, 46], "object"),
        (2, hand, "hand"), (2, [34, 22, 54, 42], "object"),
        (3, [100, 100, 120, 120], "hand"), (3, [110, 110, 140, 140], "object"),
        (4, [100, 100, 120, 120], "hand"), (4, [110, 110, 140, 140], "object"),
        (5, [200, 0, 220, 20], "hand"), (5, [230, 0, 250, 20], "object"),
        (6, [300, 0, 320, 20], "hand"), (6, [310, 10, 330, 30], "object"),
    ]  # fmt: skip
    tracks = Tracks.from_boxes([r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows])
    contact = with_contact(tracks, min_overlap=0.2, moving_px=2.0).contact
    assert contact[tracks.is_hand].tolist() == ["portable", "portable", "portable", "stationary", "stationary",
                                               "none", "none"]  # fmt: skip
    # frame 6 overlaps, but alone in time (frame 5 has no contact and the hands are far apart): a flicker


def test_spec_parsing_and_errors(tmp_path):
    detector = load_detector("zero-shot:some/model,object_threshold=0.1,batch_size=4")
    assert isinstance(detector, ZeroShotDetector) and detector.model == "some/model"
    assert (detector.object_threshold, detector.batch_size, detector.prompts[0]) == (0.1, 4, "hand")
    assert "apple" in detector.prompts and detector.settings()["hand_threshold"] == 0.3
    bad = [("", "needs a model"), ("m,colour=red", "colour=red"), ("m,hand_threshold=x", "x"),
           ("m,hand_threshold=2", r"\[0, 1\]"), ("m,objects=some", "vocabulary or generic")]  # fmt: skip
    for spec, message in bad:
        with pytest.raises(DetectorError, match=message):
            parse_spec(spec)
    missing = ZeroShotDetector(str(tmp_path / "nowhere"))
    with pytest.raises(DetectorError, match="cannot load model .*nowhere"):
        missing.detect(clip_frames(1), np.array([0]), "c")


def test_predict_runs_the_zero_shot_detector_on_a_clip(tiny_models, tmp_path):
    from v2c_data.pipeline.predict import ClipTask, PredictSettings, analyse_clip
    from v2c_data.video import encode_video

    frames = clip_frames(12, 48, 64)
    path = encode_video(tmp_path / "clip.mp4", frames, 12)
    spec = f"zero-shot:{tiny_models['owlv2']},hand_threshold=0,object_threshold=0"
    settings = PredictSettings(detector=spec, dense_tracking=False)
    result = analyse_clip(ClipTask("self:clip", str(path), str(tmp_path / "media"), "self/clip/crops/c"), settings)
    assert result.reason != "detector_error", result.detail
    assert (result.num_frames, result.width, result.height) == (12, 64, 48)
    assert result.tracks and {t["kind"] for t in result.tracks} <= {"hand", "object"}
    assert all(set(t["frame_index"]) <= set(result.keyframes) for t in result.tracks)

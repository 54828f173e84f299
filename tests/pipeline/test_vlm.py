"""The namers run their real transformers code paths on tiny random models loaded from disk."""

from __future__ import annotations

import numpy as np
import pytest

from v2c_data.pipeline.vlm import PROMPT, ClipNamer, NamerError, VLMNamer, load_namer

pytest.importorskip("transformers")


def _crops(n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 255, (20 + 7 * i, 30, 3), dtype=np.uint8) for i in range(n)]


def _greedy_by_hand(namer: VLMNamer, crop: np.ndarray, steps: int) -> str:
    """The answer to one crop by argmax over the model's logits, one token at a time (no ``generate``)."""
    import torch
    from PIL import Image

    image = Image.fromarray(np.ascontiguousarray(crop[..., ::-1]))
    inputs = namer._processor(images=[image], text=[namer.prompt_text()], return_tensors="pt")
    ids, new = inputs["input_ids"], []
    with torch.inference_mode():
        for _ in range(steps):
            logits = namer._model(input_ids=ids, attention_mask=torch.ones_like(ids),
                                  pixel_values=inputs["pixel_values"]).logits  # fmt: skip
            token = logits[0, -1].argmax().item()
            if token == namer._processor.tokenizer.eos_token_id:
                break
            new.append(token)
            ids = torch.cat([ids, torch.tensor([[token]])], dim=1)
    return namer._processor.tokenizer.decode(new, skip_special_tokens=True).strip()


def test_vlm_names_a_batch_greedily_with_left_padding(tiny_llava):
    namer = VLMNamer(str(tiny_llava), batch_size=2, max_new_tokens=3)
    crops = _crops(3)
    answers = namer.name_crops(crops)
    assert answers == [_greedy_by_hand(namer, crop, 3) for crop in crops]  # padding changes no answer
    assert namer._processor.tokenizer.padding_side == "left"
    assert PROMPT.split()[0].lower() in namer.prompt_text().lower()
    assert namer.name_crops(_crops(3)) == answers  # greedy: deterministic


def test_vlm_answers_do_not_depend_on_batching(tiny_llava):
    one_by_one = VLMNamer(str(tiny_llava), batch_size=1, max_new_tokens=3).name_crops(_crops(2))
    batched = VLMNamer(str(tiny_llava), batch_size=2, max_new_tokens=3).name_crops(_crops(2))
    assert one_by_one == batched


def test_clip_namer_answers_a_vocabulary_category(tiny_clip):
    from v2c_data.objects import vocabulary

    answers = ClipNamer(str(tiny_clip)).name_crops(_crops(2))
    assert len(answers) == 2 and set(answers) <= set(vocabulary().names)


@pytest.mark.parametrize(
    ("spec", "kind", "model"),
    [pytest.param("clip:m", "clip", "m", id="clip"), pytest.param("vlm:org/m", "vlm", "org/m", id="vlm"),
     pytest.param("llava-hf/llava-1.5-7b-hf", "vlm", "llava-hf/llava-1.5-7b-hf", id="bare-hub-id"),
     pytest.param("C:/models/m", "vlm", "C:/models/m", id="colon-in-a-path")],
)  # fmt: skip
def test_load_namer_by_name(spec, kind, model):
    settings = load_namer(spec).settings()  # what the run stores: the kind and the model named, nothing loaded
    assert (settings["kind"], settings["model"]) == (kind, model)
    assert settings.get("prompt", PROMPT) == PROMPT


def test_missing_model_folder_is_a_clear_error(tmp_path):
    with pytest.raises(NamerError, match="cannot load model .*nowhere"):
        VLMNamer(str(tmp_path / "nowhere")).name_crops(_crops(1))

"""The namers run their real transformers code paths on tiny random models loaded from disk."""

from __future__ import annotations

import numpy as np
import pytest

from v2c_data.pipeline.vlm import PROMPT, ClipNamer, NamerError, VLMNamer, load_namer

pytest.importorskip("transformers")


def _crops(n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 255, (20 + 7 * i, 30, 3), dtype=np.uint8) for i in range(n)]


def test_vlm_names_a_batch_greedily_with_left_padding(tiny_llava):
    namer = VLMNamer(str(tiny_llava), batch_size=2, max_new_tokens=3)
    answers = namer.name_crops(_crops(3))
    assert len(answers) == 3 and all(isinstance(a, str) for a in answers)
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
    ("spec", "kind"),
    [pytest.param("clip:m", ClipNamer, id="clip"), pytest.param("vlm:m", VLMNamer, id="vlm"),
     pytest.param("llava-hf/llava-1.5-7b-hf", VLMNamer, id="bare-hub-id")],
)  # fmt: skip
def test_load_namer_by_name(spec, kind):
    assert isinstance(load_namer(spec), kind)


def test_missing_model_folder_is_a_clear_error(tmp_path):
    with pytest.raises(NamerError, match="cannot load model .*nowhere"):
        VLMNamer(str(tmp_path / "nowhere")).name_crops(_crops(1))

"""Fixtures of the pipeline tests: tiny randomly initialised vision-language and CLIP models on disk, and real
footage (Debian opencv-doc's cup and box clips).

The models are built from configs (no download) and saved to a temp folder, so the real ``from_pretrained``
code paths of :mod:`v2c_data.pipeline.vlm` load them by path, offline.
"""

from __future__ import annotations

from pathlib import Path

import pytest

WORDS = [
    "what", "object", "is", "shown", "in", "this", "image", "?", "respond", "with", "only", "the", "name", ".",
    "user", "assistant", ":", "cup", "bottle", "apple", "bowl", "box", "spoon", "a", "photo", "of",
]  # fmt: skip


def _tokenizer(special: list[str]):
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    vocab = {token: i for i, token in enumerate(["<pad>", "<s>", "</s>", "<unk>", *WORDS])}
    backend = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    backend.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.WhitespaceSplit(), pre_tokenizers.Punctuation()])
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=backend, pad_token="<pad>", bos_token="<s>", eos_token="</s>", unk_token="<unk>"
    )
    tokenizer.add_special_tokens({"additional_special_tokens": special})
    return tokenizer


CHAT_TEMPLATE = (
    "{% for message in messages %}{{ message['role'] }} : {% for part in message['content'] %}"
    "{% if part['type'] == 'image' %}<image> {% else %}{{ part['text'] }} {% endif %}{% endfor %}{% endfor %}"
    "{% if add_generation_prompt %}assistant : {% endif %}"
)


@pytest.fixture(scope="session")
def tiny_llava(tmp_path_factory) -> Path:
    """A tiny random LLaVA (CLIP vision tower + Llama) with its LlavaProcessor, saved to a folder."""
    import torch
    from transformers import (
        CLIPImageProcessor,
        CLIPVisionConfig,
        LlamaConfig,
        LlavaConfig,
        LlavaForConditionalGeneration,
        LlavaProcessor,
    )

    path = tmp_path_factory.mktemp("tiny-llava")
    tokenizer = _tokenizer(["<image>"])
    image_token_id = tokenizer.convert_tokens_to_ids("<image>")
    vision = CLIPVisionConfig(
        hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2, image_size=32, patch_size=8
    )
    text = LlamaConfig(
        vocab_size=len(tokenizer), hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2,
        num_key_value_heads=2, max_position_embeddings=128, pad_token_id=tokenizer.pad_token_id,
        bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.eos_token_id,
    )  # fmt: skip
    config = LlavaConfig(
        vision_config=vision, text_config=text, image_token_index=image_token_id, vision_feature_layer=-1,
        vision_feature_select_strategy="default", pad_token_id=tokenizer.pad_token_id,
    )  # fmt: skip
    torch.manual_seed(0)
    LlavaForConditionalGeneration(config).eval().save_pretrained(path)
    image_processor = CLIPImageProcessor(size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32})
    processor = LlavaProcessor(
        image_processor=image_processor, tokenizer=tokenizer, patch_size=8, vision_feature_select_strategy="default",
        num_additional_image_tokens=1, chat_template=CHAT_TEMPLATE,
    )  # fmt: skip
    processor.save_pretrained(path)
    return path


@pytest.fixture(scope="session")
def tiny_clip(tmp_path_factory) -> Path:
    """A tiny random CLIP (zero-shot image classification) with a WordLevel tokenizer, saved to a folder."""
    import torch
    from transformers import CLIPConfig, CLIPImageProcessor, CLIPModel, CLIPProcessor

    path = tmp_path_factory.mktemp("tiny-clip")
    tokenizer = _tokenizer([])
    from v2c_data.objects import vocabulary

    tokenizer.add_tokens([w for name in vocabulary().names for w in name.split() if w not in tokenizer.get_vocab()])
    config = CLIPConfig(
        text_config={"vocab_size": len(tokenizer), "hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1,
                     "num_attention_heads": 2, "max_position_embeddings": 32, "pad_token_id": tokenizer.pad_token_id,
                     "bos_token_id": tokenizer.bos_token_id, "eos_token_id": tokenizer.eos_token_id},
        vision_config={"hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2,
                       "image_size": 32, "patch_size": 8},
        projection_dim=8,
    )  # fmt: skip
    torch.manual_seed(0)
    CLIPModel(config).eval().save_pretrained(path)
    image_processor = CLIPImageProcessor(size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32})
    CLIPProcessor(image_processor=image_processor, tokenizer=tokenizer).save_pretrained(path)
    return path


@pytest.fixture(scope="session")
def opencv_doc_footage(tmp_path_factory) -> Path:
    """A folder holding opencv-doc's ``cup.mp4`` and ``box.mp4`` (a hand moving a cup, a box); skips without them."""
    from v2c_data.testing import opencv_doc_clip

    folder = tmp_path_factory.mktemp("opencv-doc")
    if None in [opencv_doc_clip(name, folder) for name in ("cup.mp4", "box.mp4")]:
        pytest.skip("Debian opencv-doc clips not found (make test unpacks them into .cache/opencv-doc)")
    return folder


@pytest.fixture(scope="session")
def opencv_doc_frames(opencv_doc_footage) -> dict:
    """The two clips' analysis frames, as ``v2c predict`` decodes them, by file name."""
    from v2c_data.pipeline.analyse import PredictSettings, _decode

    return {name: _decode(str(opencv_doc_footage / name), PredictSettings()).frames for name in ("cup.mp4", "box.mp4")}

"""Naming the selected crops: a vision-language model (the method's choice) or a closed-vocabulary CLIP.

``vlm:MODEL`` (or a bare ``MODEL``): any ``transformers`` image-text-to-text model, a hub id or a local
folder (e.g. ``llava-hf/llava-1.5-7b-hf``), loaded with ``AutoModelForImageTextToText`` +
``AutoProcessor``. Each crop is asked the paper's fixed prompt :data:`PROMPT` through the processor's
chat template; crops go in batches with left padding, decoding is greedy with a few new tokens, and the
answer text is kept raw (the pipeline normalises it with :func:`v2c_data.objects.normalize`).

``learned:PATH``: the closed loop's namer (``WS/learn/RUN/namer.npz`` of ``v2c learn``; ``v2c predict --namer
learned`` takes the newest): the offline image embedding of each crop against the names reviewers gave.

``clip:MODEL``: the ablation "w/o VLM": transformers' zero-shot image classification over the
categories of ``annotations/objects.yaml``; the answer is the best category.

Nothing is downloaded unless the user names a hub id; torch and transformers are imported only here,
when a namer is loaded.

>>> load_namer("none") is None
True
>>> load_namer("clip:")
Traceback (most recent call last):
...
v2c_data.pipeline.vlm.NamerError: namer 'clip:' needs a model: clip:MODEL (a hub id or a local folder)
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from v2c_data.errors import V2CError

PROMPT = "What object is shown in this image? Respond with only the object name."
DEFAULT_MAX_NEW_TOKENS = 8
DEFAULT_BATCH_SIZE = 8


class NamerError(V2CError, RuntimeError):
    """A namer cannot be loaded or run."""


class Namer(Protocol):
    """Names BGR crops; ``settings()`` is stored with the run."""

    def name_crops(self, crops_bgr: list[np.ndarray]) -> list[str]:
        """One raw answer per crop, in order."""
        ...

    def settings(self) -> dict:
        """What identifies the namer."""
        ...


def _to_pil(crop_bgr: np.ndarray):
    from PIL import Image

    return Image.fromarray(np.ascontiguousarray(crop_bgr[..., ::-1]))


def _device(requested: str | None) -> str:
    import torch

    return requested or ("cuda" if torch.cuda.is_available() else "cpu")


def _load_error(model: str, err: Exception) -> NamerError:
    return NamerError(
        f"cannot load model {model!r} ({type(err).__name__}: {err}); give a local folder with the model and "
        f"its processor, or a hub id to download"
    )


class VLMNamer:
    """Asks an image-text-to-text model :data:`PROMPT` about each crop (see the module docstring)."""

    def __init__(
        self,
        model: str,
        batch_size: int = DEFAULT_BATCH_SIZE,
        max_new_tokens: int = DEFAULT_MAX_NEW_TOKENS,
        device: str | None = None,
    ):
        self.model_name = model
        self.batch_size = batch_size
        self.max_new_tokens = max_new_tokens
        self.device = device
        self._model = self._processor = None

    def settings(self) -> dict:
        return {"kind": "vlm", "model": self.model_name, "prompt": PROMPT, "max_new_tokens": self.max_new_tokens}

    def setup(self) -> None:
        """Load the processor and model (once)."""
        if self._model is not None:
            return
        from transformers import AutoModelForImageTextToText, AutoProcessor

        try:
            self._processor = AutoProcessor.from_pretrained(self.model_name)
            self._model = AutoModelForImageTextToText.from_pretrained(self.model_name)
        except (OSError, ValueError, KeyError) as err:
            raise _load_error(self.model_name, err) from err
        self._processor.tokenizer.padding_side = "left"
        self.device = _device(self.device)
        self._model.to(self.device).eval()

    def prompt_text(self) -> str:
        """The chat-templated prompt sent with every crop."""
        self.setup()
        messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": PROMPT}]}]
        return self._processor.apply_chat_template(messages, add_generation_prompt=True, tokenize=False)

    def name_crops(self, crops_bgr: list[np.ndarray]) -> list[str]:
        import torch

        self.setup()
        prompt = self.prompt_text()
        tokenizer = self._processor.tokenizer
        answers: list[str] = []
        for start in range(0, len(crops_bgr), self.batch_size):
            images = [_to_pil(crop) for crop in crops_bgr[start : start + self.batch_size]]
            inputs = self._processor(images=images, text=[prompt] * len(images), padding=True, return_tensors="pt")
            inputs = inputs.to(self.device)
            with torch.inference_mode():
                output = self._model.generate(
                    **inputs,
                    max_new_tokens=self.max_new_tokens,
                    do_sample=False,
                    pad_token_id=tokenizer.pad_token_id,
                )
            new_tokens = output[:, inputs["input_ids"].shape[1] :]
            answers += [text.strip() for text in tokenizer.batch_decode(new_tokens, skip_special_tokens=True)]
        return answers


class ClipNamer:
    """Zero-shot image classification over the object vocabulary (the paper's "w/o VLM" ablation)."""

    def __init__(self, model: str, labels: list[str] | None = None, batch_size: int = DEFAULT_BATCH_SIZE):
        from v2c_data.objects import vocabulary

        self.model_name = model
        self.labels = labels or vocabulary().names
        self.batch_size = batch_size
        self._classifier = None

    def settings(self) -> dict:
        return {"kind": "clip", "model": self.model_name, "labels": self.labels}

    def setup(self) -> None:
        if self._classifier is not None:
            return
        from transformers import pipeline

        try:
            self._classifier = pipeline("zero-shot-image-classification", model=self.model_name, device=_device(None))
        except (OSError, ValueError, KeyError) as err:
            raise _load_error(self.model_name, err) from err

    def name_crops(self, crops_bgr: list[np.ndarray]) -> list[str]:
        self.setup()
        if not crops_bgr:
            return []
        results = self._classifier(
            [_to_pil(crop) for crop in crops_bgr], candidate_labels=self.labels, batch_size=self.batch_size
        )
        return [str(ranked[0]["label"]) for ranked in results]


def load_namer(spec: str | None) -> Namer | None:
    """The namer of ``spec``: ``None``/``none`` none, ``clip:MODEL`` a :class:`ClipNamer`, else a :class:`VLMNamer`."""
    if spec is None or spec == "none":
        return None
    kind, sep, model = spec.partition(":")
    if sep and kind == "learned":  # v2c learn's namer file (``v2c predict --namer learned`` resolves the newest)
        from v2c_data.learn import LearnedNamer

        return LearnedNamer(model)
    if sep and kind in ("clip", "vlm"):
        if not model:
            raise NamerError(f"namer {spec!r} needs a model: {kind}:MODEL (a hub id or a local folder)")
        return ClipNamer(model) if kind == "clip" else VLMNamer(model)
    return VLMNamer(spec)

"""The action branch: a ResNet-50 with Temporal Shift Modules (TSM) over the ten primitives.

What it is: torchvision's ResNet-50 where every bottleneck's residual branch starts with a
zero-parameter temporal shift (1/8 of the channels come from frame t+1, 1/8 from t-1, the rest stay,
zero-filled at the clip's ends, no wrap-around). The identity path is untouched ("residual shift").
Per-frame scores are averaged over the segments (average consensus); a linear head maps the 2048
pooled features to the ten :data:`~v2c_data.schema.PRIMITIVES`.

The paper's equation writes C/4 channels per direction, the first group from t-1; this module follows
the issue and the reference code instead (``fold_div=8``, the first group from t+1), which is what
reference checkpoints were trained with. ``TSM(fold_div=4)`` gives the equation's shares.

Module names follow the reference implementation (mit-han-lab/temporal-shift-module), so its
checkpoints load: ``module.base_model.layer1.0.conv1.net.weight`` is this model's
``base_model.layer1.0.conv1.net.weight`` and ``module.new_fc.weight`` its head.

The clip-level frame sampling (TSN segments) and the image transforms are in :mod:`.data`; checkpoints
of ``v2c train`` and reference ones load with :func:`load_model`.

>>> import torch
>>> x = torch.arange(4.0 * 8).reshape(4, 8, 1, 1)   # one clip: 4 frames x 8 channels
>>> temporal_shift(x, num_segments=4)[:, :2, 0, 0]  # channel 0 from t+1, channel 1 from t-1
tensor([[ 8.,  0.],
        [16.,  1.],
        [24.,  9.],
        [ 0., 17.]])
"""

from __future__ import annotations

import pickle
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

from v2c_data.action import ActionError
from v2c_data.errors import V2CError
from v2c_data.schema import PRIMITIVES


class WeightsError(V2CError):
    """A weights file cannot be read or does not fit the model."""


def temporal_shift(x: torch.Tensor, num_segments: int, fold_div: int = 8) -> torch.Tensor:
    """Shift ``1/fold_div`` of the channels one frame back and ``1/fold_div`` one frame forward.

    Args:
        x: features of shape ``(batch * num_segments, C, H, W)``, frames of a clip consecutive.
        num_segments: frames per clip.
        fold_div: the shifted share; 8 shifts 1/8 of the channels each way. Raising it shifts fewer
            channels (less temporal mixing, closer to a plain 2D network); lowering it mixes more
            and leaves less of each frame's own spatial features.

    Returns:
        A new tensor of the same shape: channels ``[0, C/fold_div)`` hold frame t+1, channels
        ``[C/fold_div, 2C/fold_div)`` hold frame t-1, the others frame t; missing neighbours are zero.
    """
    frames, channels, height, width = x.shape
    if frames % num_segments:
        raise ValueError(f"temporal_shift: {frames} frames is not a multiple of {num_segments} segments")
    clips = x.view(frames // num_segments, num_segments, channels, height, width)
    fold = channels // fold_div
    out = torch.empty_like(clips)  # one pass over the features: each element written once
    out[:, :-1, :fold] = clips[:, 1:, :fold]
    out[:, -1, :fold] = 0
    out[:, 1:, fold : 2 * fold] = clips[:, :-1, fold : 2 * fold]
    out[:, 0, fold : 2 * fold] = 0
    out[:, :, 2 * fold :] = clips[:, :, 2 * fold :]
    return out.view(frames, channels, height, width)


class TemporalShift(nn.Module):
    """Wraps ``net`` (a bottleneck's first convolution) so that its input is temporally shifted first.

    Holds no parameters of its own; ``net`` keeps its name so reference checkpoints load.
    """

    def __init__(self, net: nn.Module, num_segments: int, fold_div: int = 8) -> None:
        super().__init__()
        self.net = net
        self.num_segments = num_segments
        self.fold_div = fold_div

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Shift, then apply the wrapped module."""
        return self.net(temporal_shift(x, self.num_segments, self.fold_div))


class TSM(nn.Module):
    """TSM ResNet-50 classifier of clips ``(batch, num_segments, 3, H, W)`` into ``num_classes`` scores.

    It is not a frame classifier: the scores of a clip's frames are averaged before they are returned.
    Dropout sits where the reference puts it (``base_model.fc``), the head is ``new_fc``.

    >>> model = TSM(num_segments=2)
    >>> model.eval()(torch.zeros(1, 2, 3, 32, 32)).shape
    torch.Size([1, 10])
    """

    def __init__(
        self,
        num_segments: int = 8,
        num_classes: int = len(PRIMITIVES),
        dropout: float = 0.5,
        fold_div: int = 8,
    ) -> None:
        import torchvision  # here, not at import: a Ray or DataLoader worker decoding test views builds no model

        super().__init__()
        self.num_segments = num_segments
        self.base_model = torchvision.models.resnet50(weights=None)
        feature_dim = self.base_model.fc.in_features
        self.base_model.fc = nn.Dropout(p=dropout)
        for layer in (
            self.base_model.layer1,
            self.base_model.layer2,
            self.base_model.layer3,
            self.base_model.layer4,
        ):
            for block in layer:
                block.conv1 = TemporalShift(block.conv1, num_segments, fold_div)
        self.new_fc = nn.Linear(feature_dim, num_classes)
        nn.init.normal_(self.new_fc.weight, 0.0, 0.001)
        nn.init.zeros_(self.new_fc.bias)

    def forward(self, clips: torch.Tensor) -> torch.Tensor:
        """Class scores (logits) ``(batch, num_classes)`` of ``clips`` ``(batch, segments, 3, H, W)``."""
        batch, segments = clips.shape[:2]
        if segments != self.num_segments:
            raise ValueError(f"TSM: clips have {segments} frames, the model was built for {self.num_segments}")
        frames = clips.reshape(batch * segments, *clips.shape[2:])
        scores = self.new_fc(self.base_model(frames))
        return scores.view(batch, segments, -1).mean(dim=1)


# What torch.load's weights-only unpickler raises on a file that is not a (safe) PyTorch file.
_UNREADABLE = (OSError, RuntimeError, EOFError, ValueError, KeyError, IndexError, TypeError, pickle.UnpicklingError)


def read_torch_file(path: str | Path) -> object:
    """``torch.load`` of ``path`` on the CPU, tensors and plain containers only (no code runs)."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except _UNREADABLE as err:
        raise WeightsError(f"{path}: cannot read as a PyTorch weights file ({type(err).__name__}: {err})") from err


def load_weights_file(path: str | Path) -> dict[str, torch.Tensor]:
    """Read a state dict (or a checkpoint holding one under ``state_dict`` / ``model``) from ``path``."""
    loaded = read_torch_file(path)
    if isinstance(loaded, Mapping):
        for key in ("state_dict", "model"):
            if isinstance(loaded.get(key), Mapping):
                loaded = loaded[key]
                break
    if not isinstance(loaded, Mapping) or not all(isinstance(v, torch.Tensor) for v in loaded.values()):
        raise WeightsError(f"{path}: expected a state dict of tensors, found {type(loaded).__name__}")
    return dict(loaded)


def load_tsm_state(model: TSM, state: Mapping[str, torch.Tensor], where: str) -> None:
    """Load our own or a reference TSM state dict (``module.`` prefixes stripped) into ``model``.

    Raises:
        WeightsError: keys or shapes do not match, naming ``where`` and the first offending keys.
    """
    state = {key.removeprefix("module."): value for key, value in state.items()}
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise WeightsError(
            f"{where}: not a TSM ResNet-50 checkpoint: missing keys {missing[:3]}"
            f"{'...' if len(missing) > 3 else ''}, unexpected keys {unexpected[:3]}"
            f"{'...' if len(unexpected) > 3 else ''}"
        )
    wrong = [k for k, v in state.items() if v.shape != expected[k].shape]
    if wrong:
        key = wrong[0]
        raise WeightsError(
            f"{where}: {key} has shape {tuple(state[key].shape)}, the model expects "
            f"{tuple(expected[key].shape)} (a head over {len(PRIMITIVES)} primitives?)"
        )
    model.load_state_dict(state)


def load_imagenet_backbone(model: TSM, path: str | Path) -> int:
    """Copy a torchvision ``resnet50`` ImageNet state dict from ``path`` into ``model.base_model``.

    The 1000-class ``fc`` is dropped (the head stays freshly initialised). Returns the tensors copied.
    """
    state = load_weights_file(path)
    target = model.base_model.state_dict()
    mapped = {}
    for key, value in state.items():
        if key.startswith("fc."):
            continue
        name = key.replace(".conv1.", ".conv1.net.") if key.startswith("layer") else key
        mapped[name] = value
    missing = sorted(set(target) - set(mapped))
    wrong = [k for k in mapped if k not in target or mapped[k].shape != target[k].shape]
    if missing or wrong:
        raise WeightsError(
            f"{path}: not a torchvision resnet50 state dict (missing {missing[:3]}, "
            f"unexpected or misshapen {wrong[:3]})"
        )
    model.base_model.load_state_dict(mapped, strict=True)
    return len(mapped)


def load_model(checkpoint: str | Path, num_segments: int | None = None) -> tuple[TSM, dict]:
    """A TSM from our ``last.pt`` or a reference checkpoint, and the training config it carries (or {}).

    ``num_segments`` overrides the checkpoint's (reference checkpoints do not record it: default 8).
    """
    checkpoint = Path(checkpoint)
    loaded = read_torch_file(checkpoint)
    if isinstance(loaded, dict) and loaded.get("format") == "v2c-tsm":
        config, state = loaded["config"], loaded["model"]
    else:
        config, state = {}, load_weights_file(checkpoint)
    model = TSM(num_segments=num_segments or config.get("num_segments", 8), dropout=config.get("dropout", 0.5))
    load_tsm_state(model, state, str(checkpoint))
    return model, config


def resolve_device(name: str) -> torch.device:
    """``auto`` -> CUDA when present, else CPU; anything else as given."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ActionError(f"device {name!r}: CUDA is not available here (use --device cpu or auto)")
    return device

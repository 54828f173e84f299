"""The action model: a TSM ResNet-50 over the ten primitives, as one package.

- :mod:`.model`: the network (:class:`~.model.TSM`), weights files and checkpoints (:func:`~.model.load_model`);
- :mod:`.data`: clips of an export or a workspace as tensors (TSN sampling, train and test views, loader);
- :mod:`.train`: ``v2c train`` (:func:`~.train.train_action`), resumable, the paper's recipe by default;
- :mod:`.test`: ``v2c test-action`` (:func:`~.test.run_action_test`), top-k per clip and per split;
- :mod:`.topk`: the one top-k rule (fractions), which ``v2c evaluate`` imports too; it needs no torch.

Importing this package imports no torch (only :mod:`.model`, :mod:`.data`, :mod:`.train` and :mod:`.test`
do), so the core can use :mod:`.topk`. Nothing here imports the stages above it (evaluate, review, the CLI).
"""

from v2c_data.errors import V2CError


class ActionError(V2CError):
    """An export, a workspace or a checkpoint cannot be used for the action model."""

"""What the losses share: torchrl's accepted keys, read once and handed to the model under its own keys."""

from __future__ import annotations

from dataclasses import dataclass, fields

from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.objectives import LossModule

from .. import keys


@dataclass
class SelectorKeys:
    """What a mode selector's loss reads: per-view observation features and task embedding ``[B, V, D]``."""

    obs_features: NestedKey = keys.OBS_FEATURES
    task_embedding: NestedKey = keys.TASK_EMBEDDING


class KeyedLoss(LossModule):
    """A LossModule whose ``tensor_keys`` (its ``_AcceptedKeys``, changed with :meth:`set_keys`) are all it reads.

    ``in_keys`` lists them and follows :meth:`set_keys`; :meth:`model_input` gathers those named in
    ``model_keys`` (accepted-key name -> the key the model reads) into the tensordict the model takes. A
    subclass sets ``out_keys`` and calls ``_set_in_keys()`` in its ``__init__``.
    """

    model_keys: dict[str, NestedKey] = {}

    def _set_in_keys(self) -> None:
        self.in_keys = [getattr(self.tensor_keys, f.name) for f in fields(self.tensor_keys)]

    def _forward_value_estimator_keys(self, **kwargs) -> None:  # no value estimator: only in_keys follow
        self._set_in_keys()

    def model_input(self, tensordict: TensorDictBase) -> TensorDict:
        """The model's inputs, under its keys; a KeyError names every accepted key missing from ``tensordict``."""
        if missing := [k for k in self.in_keys if tensordict.get(k, None) is None]:
            raise KeyError(f"{type(self).__name__} needs {missing} in the tensordict")
        return TensorDict({key: tensordict.get(getattr(self.tensor_keys, name)) for name, key in self.model_keys.items()},
                          batch_size=tensordict.batch_size, device=tensordict.device)

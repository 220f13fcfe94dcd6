"""Streaming (online) inference: encode the map once, predict every step from new agent and light states.

    session = model.stream(map_valid, map_attr, map_pose)      # PointNet + intra-map encoder, once
    for each step:
        valid, conf, pred = session.step(agent_valid, agent_type, agent_attr, agent_pose,
                                         tl_valid, tl_attr, tl_pose)

``step`` equals ``model(...)`` on the same inputs (it runs the same code after the map block).
The session keeps everything that depends on the map alone (:class:`hptr.model.MapEncoding`):
the encoded map tokens, the map-to-map neighbour selection, and each decoder layer's
normalisation of the map tokens (the map part of its keys/values). Only traffic lights and
agents are encoded, selected and attended each step.

CUDA graphs: a step does no host synchronisation, no ``.item()``, and branches only on shapes
and on the model's configuration, never on tensor values; with fixed-size inputs (pad agents and
lights to a fixed count and mark the padding invalid) every step has the same shapes and the same
kernels, so it can be captured once and replayed with the inputs copied into static buffers. The
session's tensors are never written to, so they can serve as the graph's static map inputs.
Run the session under ``torch.inference_mode()`` (or ``no_grad``) for online use.
"""

from __future__ import annotations

from typing import Tuple

from torch import Tensor

from .model import HPTR, MapEncoding


class StreamSession:
    """A map encoded once, and :meth:`step` predicting from agent and traffic-light states."""

    def __init__(self, model: HPTR, map_encoding: MapEncoding) -> None:
        self.model = model
        self.map = map_encoding

    @property
    def batch_size(self) -> int:
        return self.map.batch_size

    def step(self, agent_valid: Tensor, agent_type: Tensor, agent_attr: Tensor, agent_pose: Tensor,
             tl_valid: Tensor, tl_attr: Tensor, tl_pose: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        """Predict for one step; arguments and outputs as in :meth:`hptr.HPTR.forward`.

        The scene batch B must be the map's.
        """
        self.model._check_step_inputs({"B": self.batch_size}, agent_valid, agent_type, agent_attr, agent_pose,
                                      tl_valid, tl_attr, tl_pose)
        return self.model._predict(self.map, agent_valid, agent_type, agent_attr, agent_pose,
                                   tl_valid, tl_attr, tl_pose)

    __call__ = step

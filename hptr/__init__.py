"""hptr: the HPTR motion-prediction model (NeurIPS 2023) built on ``knarpe_kernels``.

    model = hptr.HPTR()                                   # WOMD configuration
    report = hptr.load_published_state_dict(model, sd)    # a published checkpoint's state dict
    valid, conf, pred = model(agent_valid, agent_type, agent_attr, agent_pose,
                              map_valid, map_attr, map_pose, tl_valid, tl_attr, tl_pose)
    session = model.stream(map_valid, map_attr, map_pose) # online: the map once,
    valid, conf, pred = session.step(agent_valid, agent_type, agent_attr, agent_pose,
                                     tl_valid, tl_attr, tl_pose)  # then every step
"""

from .model import HPTR, MapEncoding
from .stream import StreamSession

_PUBLISHED = ("load_published_state_dict", "to_published_state_dict", "LoadReport", "PublishedStateDictError")

__all__ = ["HPTR", "MapEncoding", "StreamSession", *_PUBLISHED]


def __getattr__(name: str):
    # hptr.published is imported on first use, so that `python -m hptr.published` runs it fresh
    if name in _PUBLISHED:
        from . import published

        return getattr(published, name)
    raise AttributeError(f"module 'hptr' has no attribute {name!r}")

"""The YADE engine (public interface): ``reftri.yade.engine(...)`` and ``reftri.yade.close()``.

The adapter lives in `reftri.sim.yade`; this module is the name user scripts import.
"""
from reftri.sim.yade import DEFAULT_LABEL, YadeHook, close, engine, fire, hook  # noqa: F401

__all__ = ["DEFAULT_LABEL", "YadeHook", "close", "engine", "fire", "hook"]

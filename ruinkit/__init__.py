"""ruinkit: turn an intact USD scene into a ruin that ages over time.

Each processor (fracture, collapse, ivy, moss, trees, or a plugin of yours) writes its own
time-sampled USD layer over the untouched base scene. Importing ruinkit registers its USD
schema plugin, so do it before opening the first stage.

    >>> import ruinkit
    >>> from pxr import Usd
    >>> bool(Usd.SchemaRegistry().FindAppliedAPIPrimDefinition("RuinDestructibleAPI"))
    True
"""

__version__ = "0.1.0"

import os as _os

from pxr import Work as _Work

# USD's worker threads register types, tokens and paths in thread-timing order, and that order
# reaches the bytes of a .usdc (the same content, other bytes, from run to run). One thread,
# set before anything else loads, made repeated runs byte-identical in most trials (not all:
# see docs/guide.md, Determinism); ruinkit's own parallelism is --jobs worker processes.
# RUINKIT_USD_THREADS=N opts out.
_Work.SetConcurrencyLimit(int(_os.environ.get("RUINKIT_USD_THREADS", "1")))

from ruinkit import schema as _schema  # noqa: E402

_schema.register()

from ruinkit.errors import RuinkitError  # noqa: E402
from ruinkit.processor import Context, Param, Processor  # noqa: E402
from ruinkit.pipeline import apply, RunResult  # noqa: E402

__all__ = ["__version__", "apply", "RunResult", "Processor", "Param", "Context", "RuinkitError"]

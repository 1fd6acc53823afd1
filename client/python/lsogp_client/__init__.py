"""Python client of the lsogp learner service: stream samples into an LSOGP model running in
``lsogp-service`` and ask it for predictions and Jacobians over iceoryx2 shared memory.

>>> from lsogp_client import Client                           # doctest: +SKIP
>>> c = Client("robot", timeout=1.0)                           # doctest: +SKIP
>>> seq = c.learn([0.1] * 7, [0.3, 0.2, 0.5])                  # doctest: +SKIP
>>> J = c.jacobian([0.1] * 7, min_learned_seq=seq)             # doctest: +SKIP
"""

from .client import (
    Client,
    LsogpCapacityError,
    LsogpDimensionError,
    LsogpError,
    LsogpIngestTimeout,
    LsogpIpcError,
    LsogpRejected,
    LsogpServiceNotFound,
    LsogpTimeout,
)
from .prior import WithPrior
from . import wire

__all__ = [
    "Client",
    "LsogpError",
    "LsogpTimeout",
    "LsogpServiceNotFound",
    "LsogpDimensionError",
    "LsogpRejected",
    "LsogpIpcError",
    "LsogpCapacityError",
    "LsogpIngestTimeout",
    "WithPrior",
    "wire",
]

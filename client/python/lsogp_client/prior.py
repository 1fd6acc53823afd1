"""A prior mean over IPC, as ``lsogp::WithPrior`` does in Rust: the service learns the
residual ``y - m(x)``; this wrapper subtracts the prior before publishing and adds it (and its
Jacobian) back to the answers. The variance is the residual model's (the prior is taken as
exact).

>>> from lsogp_client import Client, WithPrior                         # doctest: +SKIP
>>> c = WithPrior(Client("robot"), mean=my_fk, jacobian=my_fk_jacobian)  # doctest: +SKIP
>>> seq = c.learn(q, y)          # publishes y - my_fk(q)                # doctest: +SKIP
>>> J = c.jacobian(q, min_learned_seq=seq)  # my_fk_jacobian(q) + the learned residual's
"""

from __future__ import annotations

from typing import Any, Callable, Dict, Optional, Tuple

import numpy as np
from numpy.typing import ArrayLike

from .client import Client, LsogpDimensionError


class WithPrior:
    """``client`` with the prior ``mean(x) -> (d_y,)`` and its ``jacobian(x) -> (d_y, d_x)``.
    Every method the wrapper does not define is the client's own (``stats``, ``params``,
    ``close``, ...), which sees residuals."""

    def __init__(
        self,
        client: Client,
        mean: Callable[[np.ndarray], ArrayLike],
        jacobian: Callable[[np.ndarray], ArrayLike],
    ) -> None:
        self.client = client
        self._mean = mean
        self._jacobian = jacobian

    def _m(self, x: np.ndarray) -> np.ndarray:
        m = np.asarray(self._mean(x), dtype=np.float64).reshape(-1)
        if m.shape[0] != self.client.output_dim:
            raise LsogpDimensionError(f"the prior gave {m.shape[0]} outputs, the model has {self.client.output_dim}")
        return m

    def learn(self, x: ArrayLike, y: ArrayLike) -> int:
        """Publish the residual ``y - mean(x)``; returns its sequence number."""
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        y = np.asarray(y, dtype=np.float64).reshape(-1)
        return self.client.learn(x, y - self._m(x))

    def learn_batch(self, xs: ArrayLike, ys: ArrayLike) -> Dict[str, int]:
        """:meth:`Client.learn_batch` of the residuals."""
        xs = np.asarray(xs, dtype=np.float64)
        ys = np.asarray(ys, dtype=np.float64)
        res = ys - np.array([self._m(x) for x in xs]).reshape(ys.shape)
        return self.client.learn_batch(xs, res)

    def predict(self, x: ArrayLike, min_learned_seq: Optional[int] = None) -> Tuple[np.ndarray, np.ndarray]:
        """``mean(x)`` plus the residual's mean, and the residual's variance."""
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        mu, var = self.client.predict(x, min_learned_seq)
        return mu + self._m(x), var

    def jacobian(self, x: ArrayLike, min_learned_seq: Optional[int] = None) -> np.ndarray:
        """``jacobian(x)`` plus the residual's Jacobian, shape ``(d_y, d_x)``."""
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        j = self.client.jacobian(x, min_learned_seq)
        return j + np.asarray(self._jacobian(x), dtype=np.float64).reshape(j.shape)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.client, name)

"""What a device block provides to the model (plant/assembly.py, plant/model.py).

A block holds every device of one type (and complexity level) with NumPy parameter arrays. It
joins the network in one of two ways:

* voltage type (GFr, machine, main grid): it owns *terminal nodes* whose voltage it fixes from its
  states, and the R-L branches from those nodes to its buses (the network block integrates them);
* current type (GFl): it injects currents into buses, which then need a shunt capacitor or a
  static element (see plant/network.py).

Evaluation happens in two passes so blocks can exchange signals through ``ctx`` (a dict): first
``publish`` for every block (after the AC network solve), then ``derivatives``. All quantities are
complex d-q phasors in the common frame at the block boundary, pu, seconds.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..network import Branches

if TYPE_CHECKING:
    from ..powerflow import PowerFlowResult


class Block:
    names: list[str]
    terminal_nodes: np.ndarray = np.zeros(0, int)
    injection_buses: np.ndarray = np.zeros(0, int)
    branches: np.ndarray  # the block's own branches (voltage type), set by ``attach``
    kind = "device"

    # ---- layout
    def state_names(self) -> list[str]:
        return []

    def attach(self, br: Branches, next_node: int, n_bus: int) -> int:
        """Add terminal nodes and branches; returns the next free node index."""
        return next_node

    # ---- evaluation
    def terminal_voltage(self, xb: np.ndarray, i_br: np.ndarray, t: float, ctx: dict) -> np.ndarray:
        return np.zeros(0, complex)

    def injection(self, xb: np.ndarray, t: float, ctx: dict) -> np.ndarray:
        return np.zeros(0, complex)

    def frequency(self, xb: np.ndarray, i_br: np.ndarray) -> np.ndarray:
        return np.zeros(0)

    def publish(self, xb: np.ndarray, v: np.ndarray, i_br: np.ndarray, t: float, ctx: dict) -> None:
        """Put signals other blocks need into ctx (e.g. DC-side power of interlinking converters)."""

    def derivatives(
        self, xb: np.ndarray, v: np.ndarray, i_br: np.ndarray, omega_com: float, t: float, ctx: dict
    ) -> np.ndarray:
        return np.zeros(0)

    # ---- initialisation and output
    def operating_point(self, pf: PowerFlowResult) -> None:
        """Take the constants the block's equations hold at the power-flow point (a machine's field
        flux and mechanical torque); called once when the model is built."""

    def initial(self, pf: PowerFlowResult, rot: complex, i_br: np.ndarray, ctx: dict) -> np.ndarray:
        """States at the power-flow operating point; also writes the block's branch currents."""
        return np.zeros(0)

    def measure(self, xb: np.ndarray, v: np.ndarray, i_br: np.ndarray, ctx: dict) -> dict[str, np.ndarray]:
        return {}

    # ---- tangents (forward mode) for the exact linearisation: seeds and tangents have a last axis k.
    # A block provides ``derivatives_jvp`` and the tangents of what it supplies to the network
    # (``terminal_voltage_jvp`` or ``injection_jvp``, and ``frequency_jvp`` for a frame reference);
    # the model checks ``has_tangents`` before it linearises.
    def has_tangents(self) -> bool:
        return type(self).derivatives_jvp is not Block.derivatives_jvp

    def _no_tangent(self) -> NotImplementedError:
        return NotImplementedError(
            f"the exact Jacobian of the {type(self).__name__} block ({self.kind}) is not "
            "implemented yet; use gridswarm.plant.model.fd_jacobian"
        )

    def terminal_voltage_jvp(
        self, xb: np.ndarray, dxb: np.ndarray, i_br: np.ndarray, di_br: np.ndarray, t: float, ctx: dict
    ) -> tuple[np.ndarray, np.ndarray]:
        raise self._no_tangent()

    def injection_jvp(self, xb: np.ndarray, dxb: np.ndarray, t: float, ctx: dict) -> tuple[np.ndarray, np.ndarray]:
        raise self._no_tangent()

    def frequency_jvp(
        self, xb: np.ndarray, dxb: np.ndarray, i_br: np.ndarray, di_br: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        raise self._no_tangent()

    def publish_jvp(
        self,
        xb: np.ndarray,
        dxb: np.ndarray,
        v: np.ndarray,
        dv: np.ndarray,
        i_br: np.ndarray,
        di_br: np.ndarray,
        t: float,
        ctx: dict,
    ) -> None:
        """``publish`` and the tangents of what it publishes (none by default)."""
        self.publish(xb, v, i_br, t, ctx)

    def derivatives_jvp(
        self,
        xb: np.ndarray,
        dxb: np.ndarray,
        v: np.ndarray,
        dv: np.ndarray,
        i_br: np.ndarray,
        di_br: np.ndarray,
        omega_com: float,
        domega_com: np.ndarray,
        t: float,
        ctx: dict,
    ) -> tuple[np.ndarray, np.ndarray]:
        raise self._no_tangent()

    def measure_jvp(
        self,
        xb: np.ndarray,
        dxb: np.ndarray,
        v: np.ndarray,
        dv: np.ndarray,
        i_br: np.ndarray,
        di_br: np.ndarray,
        ctx: dict,
    ) -> tuple[dict, dict]:
        """(measure, tangents of its outputs); no outputs by default."""
        return {}, {}


class RowBlock(Block):
    """A block whose states form a (row, device) table: ``rows`` names the rows, ``present``
    (rows, n) masks the pairs that are states; the others are absent at the block's complexity level
    (or by configuration) and read as zero."""

    rows: tuple[str, ...] = ()
    present: np.ndarray

    def state_names(self) -> list[str]:
        return [f"{self.names[i]}/{self.rows[k]}" for k, i in zip(*np.nonzero(self.present))]

    def unpack(self, xb: np.ndarray) -> np.ndarray:
        """State vector -> rows x devices table (absent entries zero)."""
        full = np.zeros(self.present.shape)
        full[self.present] = xb
        return full

    def unpack_jvp(self, dxb: np.ndarray) -> np.ndarray:
        """Tangents (n_states, k) -> (rows, devices, k)."""
        dfull = np.zeros(self.present.shape + dxb.shape[-1:])
        dfull[self.present] = dxb
        return dfull

    def pack(self, full: np.ndarray) -> np.ndarray:
        """Rows x devices table -> state vector; a leading batch axis is kept."""
        return full[..., self.present]

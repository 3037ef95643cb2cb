"""What a device block provides to the model (plant/model.py).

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

import numpy as np

from gridswarm.plant.network import Branches


class Block:
    names: list[str]
    terminal_nodes: np.ndarray = np.zeros(0, int)
    injection_buses: np.ndarray = np.zeros(0, int)
    kind = "device"

    # ---- layout
    def state_names(self) -> list[str]:
        return []

    @property
    def n_states(self) -> int:
        return len(self.state_names())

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

    def derivatives(self, xb, v, i_br, omega_com: float, t: float, ctx: dict) -> np.ndarray:
        return np.zeros(0)

    # ---- initialisation and output
    def operating_point(self, pf) -> None:
        """Take the constants the block's equations hold at the power-flow point (a machine's field
        flux and mechanical torque); called once when the model is built."""

    def initial(self, pf, rot: complex, i_br: np.ndarray, ctx: dict) -> np.ndarray:
        """States at the power-flow operating point; also writes the block's branch currents."""
        return np.zeros(0)

    def measure(self, xb, v, i_br, ctx: dict) -> dict[str, np.ndarray]:
        return {}


class RowBlock(Block):
    """A block whose states form a (row, device) table: ``rows`` names the rows, ``present``
    (rows, n) masks the pairs that are states; the others are absent at the block's complexity level
    (or by configuration) and read as zero."""

    rows: tuple[str, ...] = ()
    present: np.ndarray

    def state_names(self) -> list[str]:
        return [f"{self.names[i]}/{self.rows[k]}" for k, i in zip(*np.nonzero(self.present))]

    @property
    def n_states(self) -> int:
        return int(self.present.sum())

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

"""The plant assembled from a case: the branch table, the nodes, the device blocks, the state layout
and the index maps from element names to them.

``Assembly(system, pf)`` joins the network block (plant/network.py: lines, loads, the blocks' own
branches) and the device blocks (plant/devices/) at the power-flow point ``pf``, which sizes the
load impedances (§A.3.1) and the blocks' operating-point constants. It holds structure only: the
right-hand side on top of it is ``plant.model.Model``. Units: pu.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from gridswarm.errors import InputError, ModelError

from . import powerflow
from .devices.base import Block
from .devices.dc import DcBlock
from .devices.gfl import GflBlock
from .devices.gfr import GFrBlock
from .devices.grid import GridBlock
from .devices.sg import SgBlock
from .network import GROUND, Branches
from .system import System


@dataclass
class Layout:
    """Names and offsets of the state vector: dynamic-branch currents, bus-capacitor voltages,
    then each device block's states."""

    names: list[str]
    branch_states: np.ndarray  # branch index of each dynamic-branch state pair
    branch_slice: slice
    buscap_nodes: np.ndarray
    buscap_slice: slice
    block_slices: list[slice]

    @property
    def n(self) -> int:
        return len(self.names)


def pairs(sl: slice) -> tuple[slice, slice]:
    """The d and the q entries of a slice of (d, q) pairs in the state vector."""
    return slice(sl.start, sl.stop, 2), slice(sl.start + 1, sl.stop, 2)


def make_blocks(system: System, omega_b: float) -> list[Block]:
    """One block per device type present in the case, in case order (GFr, machines, grids, GFl, DC)."""
    blocks: list[Block] = []
    if system.gfr is not None:
        blocks.append(GFrBlock(system.gfr, omega_b, frame_reference=system.frame == "device"))
    if system.sg is not None:
        blocks.append(SgBlock(system.sg, omega_b, frame_reference=system.frame == "device" and system.gfr is None))
    if system.grid is not None:
        blocks.append(GridBlock(system.grid, omega_b))
    if system.gfl is not None:
        blocks.append(GflBlock(system.gfl, omega_b))
    if system.dc is not None:
        blocks.append(DcBlock(system.dc, system.buck, omega_b))
    return blocks


class Assembly:
    """The network and device blocks of a ``System`` (a private copy: events change it) at its
    power flow ``pf``."""

    def __init__(self, system: System, pf: powerflow.PowerFlowResult):
        self.given = system
        self.system = system = copy.deepcopy(system)
        self.bases = system.bases
        self.omega_b = system.bases.omega_b
        self.pf = pf
        net = system.net
        nb = net.n_bus
        br = Branches.empty()
        names = net.br_names or [f"{net.bus_ids[f]}-{net.bus_ids[t]}" for f, t in zip(net.br_from, net.br_to)]
        self.line_br = br.add(names, net.br_from, net.br_to, net.br_r, net.br_x, net.br_dynamic, net.br_closed, "line")
        self.load_names, self.load_br, self.load_br_r = _add_loads(br, system, pf)
        self.blocks = make_blocks(system, self.omega_b)
        node = nb
        for b in self.blocks:
            node = b.attach(br, node, nb)
        for b in self.blocks:
            b.operating_point(pf)
        self.gfr: GFrBlock | None = next((b for b in self.blocks if isinstance(b, GFrBlock)), None)
        self.grid: GridBlock | None = next((b for b in self.blocks if isinstance(b, GridBlock)), None)
        self.frame_ref = _frame_reference(system, self.blocks, self.grid)
        self.br, self.n_nodes, self.n_bus = br, node, nb
        self.z0 = (br.r.copy(), br.l.copy())  # impedances as given, for load events
        self.bus_c = net.bus_capacitance()
        self.bus_g = net.bus_g.copy()
        self.injection_buses = np.concatenate([np.zeros(0, int)] + [b.injection_buses for b in self.blocks])
        self.layout = _layout(br, self.bus_c, net.bus_ids, self.blocks)

    @property
    def n(self) -> int:
        return self.layout.n

    def need_gfr(self) -> GFrBlock:
        """The grid-forming converters' block; a ModelError for a case without any."""
        if self.gfr is None:
            raise ModelError(f"{self.system.name}: the case has no grid-forming converter")
        return self.gfr

    @property
    def grid_node(self) -> np.ndarray:
        if self.grid is None:
            raise ModelError(f"{self.system.name}: the case has no main grid")
        return self.grid.terminal_nodes

    def state_names(self) -> list[str]:
        return list(self.layout.names)

    def block_states(self, x: np.ndarray, block: Block) -> np.ndarray:
        return x[self.layout.block_slices[self.blocks.index(block)]]

    def find(self, target: str) -> tuple[str, int] | None:
        """(kind, index) of an element by its name in the case: a device (kind "gfr", "sg", "grid",
        "gfl" or "dc", its index in its block), else a line or a load ("line", "load", the index of
        its branch); None if the case has no element of that name."""
        for b in self.blocks:
            if target in b.names:
                return b.kind, b.names.index(target)
        lines = self.br.name[: self.line_br.size]  # the lines come first in the branch table
        if target in lines:
            return "line", lines.index(target)
        if target in self.load_names:
            return "load", int(self.load_br[self.load_names.index(target)])
        return None

    def element(self, target: str) -> tuple[str, int]:
        """``find``, or an InputError naming the target."""
        if (found := self.find(target)) is None:
            raise InputError(f"no element named {target!r} in case {self.system.name}")
        return found

    def element_branches(self, name: str) -> list[int]:
        """Branch indices of a line or load (a parallel load's L branch and its "/R" branch)."""
        return [i for i, n in enumerate(self.br.name) if n in (name, name + "/R")]


def _add_loads(br: Branches, system: System, pf: powerflow.PowerFlowResult) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Each load as the impedance the power flow sized (§A.3.1): series R + jX, or a parallel load
    as R (static) || L. Returns the load names, the branch of each load (its L branch when
    parallel) and the "/R" branch of each parallel load (-1 otherwise)."""
    net, loads = system.net, system.loads
    r_l, x_l = np.asarray(pf.load_r), np.asarray(pf.load_x)
    names = loads.names or [f"L{net.bus_ids[b]}" for b in loads.bus]
    main, resistor = np.full(loads.n, -1), np.full(loads.n, -1)
    for par in (False, True):
        sel = np.flatnonzero(loads.parallel == par)
        if not sel.size:
            continue
        gnd, closed = np.full(sel.size, GROUND), loads.closed[sel]
        r_main = np.zeros(sel.size) if par else r_l[sel]
        main[sel] = br.add(
            [names[k] for k in sel], loads.bus[sel], gnd, r_main, x_l[sel], loads.dynamic[sel], closed, "load"
        )
        if par:
            resistor[sel] = br.add(
                [names[k] + "/R" for k in sel],
                loads.bus[sel],
                gnd,
                r_l[sel],
                np.zeros(sel.size),
                np.zeros(sel.size, bool),
                closed,
                "load",
            )
    return names, main, resistor


def _frame_reference(system: System, blocks: list[Block], grid: GridBlock | None) -> GFrBlock | SgBlock | None:
    """The device whose frame is the common frame (frame "device"), or None (the fixed frame)."""
    if system.frame != "device":
        return None
    ref = next((b for b in blocks if isinstance(b, (GFrBlock, SgBlock))), None)
    if ref is None:
        raise ModelError("frame 'device' needs a grid-forming converter or a machine as the reference")
    if grid is not None:
        raise ModelError(
            "a main grid needs the fixed common frame (frame = 'fixed'): its phasor would "
            "turn with the integral of the reference device's frequency"
        )
    return ref


def _layout(br: Branches, bus_c: np.ndarray, bus_ids: np.ndarray, blocks: list[Block]) -> Layout:
    names: list[str] = []
    dyn = np.flatnonzero(br.dynamic)
    for k in dyn:
        sfx = ("iod", "ioq") if br.kind[k] == "coupling" else ("id", "iq")
        names += [f"{br.name[k]}/{sfx[0]}", f"{br.name[k]}/{sfx[1]}"]
    bsl = slice(0, len(names))
    caps = np.flatnonzero(bus_c > 0)
    for bus in caps:
        names += [f"bus{bus_ids[bus]}/vd", f"bus{bus_ids[bus]}/vq"]
    csl = slice(bsl.stop, len(names))
    slices = []
    for b in blocks:
        start = len(names)
        names += b.state_names()
        slices.append(slice(start, len(names)))
    return Layout(names, dyn, bsl, caps, csl, slices)

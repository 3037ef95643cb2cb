"""An Event's text as the dashboard shows it: a sentence, with the source first.

The roles write some events with a Python dict or a scenario event's parameters in them ("event
breaker L1 {'closed': True}", "stopped: {'periods': 300, 'refused': {}, ...}"), and recordings keep
them so; ``sentence`` spells those out ("plant: scenario event: breaker of L1 closed", "agent DG3:
stopped: periods 300, refused none, ..."). ``is_change`` says which events change the grid or the
network: the dashboard marks them on the curves.
"""

from __future__ import annotations

import ast
import re

# A scenario event as the plant logs it (plant/role.py): "event <kind> <target> <parameters>".
_SCENARIO_EVENT = re.compile(r"event (\w+) (\S+) (\{.*\})$")
# A breaker operated on request (plant/role.py): "<target> closed at t = 2.0000 s".
_OPERATED = re.compile(r"\S+ (closed|opened) at t = ")
_UNITS = {"s": "s", "ms": "ms", "kw": "kW", "kvar": "kvar", "pu": "pu", "hz": "Hz"}  # key suffix -> unit


def source_name(source: str) -> str:
    """ "plant/plant" -> "plant", "agent/DG3" -> "agent DG3"."""
    role, _, ident = source.partition("/")
    return role if ident in ("", role) else f"{role} {ident}"


def sentence(source: str, text: str) -> str:
    """The event ``text`` of ``source`` ("role/ident") as one readable line."""
    m = _SCENARIO_EVENT.match(text)
    if m is not None and isinstance(params := _literal(m.group(3)), dict):
        body = "scenario event: " + _scenario_event(m.group(1), m.group(2), params)
    else:
        body = _dicts_spelt_out(text)
    return f"{source_name(source)}: {body}"


def is_change(source: str, text: str) -> bool:
    """Whether the event changed the grid or the network: a scenario event or a breaker operated
    (the plant), a link set, cut or restored (the bridge)."""
    role = source.partition("/")[0]
    if role == "plant":
        return text.startswith("event ") or _OPERATED.match(text) is not None
    return role == "bridge" and text.startswith("links ")


def _scenario_event(kind: str, target: str, p: dict) -> str:
    """One of plant/events.py's kinds, with its parameters [pu]."""
    match kind:
        case "breaker":
            return f"breaker of {target} {'closed' if p.get('closed') else 'opened'}"
        case "load_scale":
            return f"load {target} scaled by {_value(p.get('factor'))}"
        case "load_set":
            return f"load {target} set to p = {_value(p.get('p'))} pu, q = {_value(p.get('q'))} pu"
        case "setpoint":
            names = (("omega_star", "ω*"), ("e_star", "E*"))
            given = [f"{name} = {_value(p[key])} pu" for key, name in names if key in p]
            return f"set points of {target}: {', '.join(given)}"
        case "trip":
            return f"{target} tripped"
    return f"{kind} {target}" + (f": {_phrase(p)}" if p else "")


def _dicts_spelt_out(text: str) -> str:
    """``text`` with each dict literal in it written as words."""
    out, i = [], 0
    while (j := text.find("{", i)) >= 0:
        k = _closing(text, j)
        value = _literal(text[j : k + 1]) if k is not None else None
        if isinstance(value, dict) and k is not None:
            out.append(text[i:j] + _phrase(value))
            i = k + 1
        else:
            out.append(text[i : j + 1])
            i = j + 1
    return "".join(out) + text[i:]


def _closing(text: str, start: int) -> int | None:
    """Index of the brace that closes the one at ``start``, None if it is not closed."""
    depth = 0
    for k in range(start, len(text)):
        depth += {"{": 1, "}": -1}.get(text[k], 0)
        if depth == 0:
            return k
    return None


def _literal(text: str) -> object:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
        return None


def _phrase(d: dict) -> str:
    """{'deadline_misses': 0, 'age_s': {'p50': 0.01}} -> "deadline misses 0, age [s] (p50 0.01)"."""
    if not d:
        return "none"
    return ", ".join(f"{_words(str(k))} {_value(v)}" for k, v in d.items())


def _words(key: str) -> str:
    *words, last = key.split("_")
    if words and last.lower() in _UNITS:
        return f"{' '.join(words)} [{_UNITS[last.lower()]}]"
    return " ".join([*words, last])


def _value(v: object) -> str:
    if isinstance(v, dict):
        return f"({_phrase(v)})" if v else "none"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list | tuple):
        return f"({', '.join(_value(x) for x in v)})"
    return "none" if v is None else str(v)

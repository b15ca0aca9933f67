"""pyfuzzylite peer of the planner's fuzzy controller, for bench/planner.py.

Runs INSIDE the separate venv made by bench/peers_setup.sh (pyfuzzylite 8 pins numpy < 2),
so it imports nothing from the project: it reads the same rule-base TOML itself.

Translation of the rule base (same as the scikit-fuzzy peer in tests/test_fuzzy_peer.py):
pyfuzzylite has no "most likely state", so each q1/q2 clause becomes an input variable
``q1_X`` / ``q2_X`` on [0, 1] with one linear term ``on`` (Ramp 0 -> 1, exact), fed q_X
when X is the most likely (resp. second most likely) state and 0 otherwise. Mamdani with
min AND, min implication, max aggregation, centroid on ``resolution`` midpoints. Term
names get ``+``/``-`` spelt ``_pos``/``_neg`` (pyfuzzylite names are identifiers).

Protocol: one JSON object on stdin
``{"rules": path, "resolution": 2000, "cases": [[q0..q6, v, depth, yaw_rate, pitch_rate], ...]}``;
one JSON object on stdout ``{"version", "outputs": [[thrust, steer, ballast], ...],
"eval_ns": [...]}``, each ``eval_ns`` timing one whole evaluation (q1/q2 translation, set
inputs, process, read outputs). An output that nothing fires is NaN in pyfuzzylite: 0 here.
"""

from __future__ import annotations

import json
import math
import sys
import time
import tomllib
from typing import Any

import fuzzylite as fl
import numpy as np

STATES = ("S", "F", "B", "L", "R", "D", "U")
INPUTS = ("v", "depth", "yaw_rate", "pitch_rate")
OUTPUTS = ("thrust", "steer", "ballast")


def ident(name: str) -> str:
    """A pyfuzzylite-safe term name."""
    return name.replace("+", "_pos").replace("-", "_neg")


def term(name: str, s: dict[str, Any]) -> Any:
    """One set as a pyfuzzylite term (same shapes: sigmoid {c, a}, gauss {m, sigma})."""
    if s["shape"] == "sigmoid":
        return fl.Sigmoid(ident(name), s["c"], s["a"])
    return fl.Gaussian(ident(name), s["m"], s["sigma"])


def top_two(q: list[float]) -> tuple[int, int]:
    """Most and second most likely state indices; ties go to the lower index."""
    i1 = 0
    for i in range(1, 7):
        if q[i] > q[i1]:
            i1 = i
    i2 = 1 if i1 == 0 else 0
    for i in range(i2 + 1, 7):
        if i != i1 and q[i] > q[i2]:
            i2 = i
    return i1, i2


class Peer:
    """A pyfuzzylite Engine built from one rule-base TOML."""

    def __init__(self, raw: dict[str, Any], resolution: int) -> None:
        crisp: dict[str, Any] = {}

        def clause(role: str, state: str) -> str:
            key = f"{role}_{state}"
            if key not in crisp:
                crisp[key] = fl.InputVariable(
                    key, minimum=0.0, maximum=1.0, terms=[fl.Ramp("on", 0.0, 1.0)]
                )
            return f"{key} is on"

        texts = []
        for r in raw["rules"]:
            parts = []
            if r.get("q1", "any") != "any":
                parts.append(clause("q1", r["q1"]))
            if r.get("q2", "any") != "any":
                parts.append(clause("q2", r["q2"]))
            parts += [f"{v} is {ident(w)}" for v, w in r.get("when", {}).items()]
            then = " and ".join(f"{o} is {ident(w)}" for o, w in r["then"].items())
            texts.append(f"if {' and '.join(parts)} then {then}")
        used = {v for r in raw["rules"] for v in r.get("when", {})}
        inputs = [
            fl.InputVariable(
                name,
                minimum=raw["inputs"][name]["range"][0],
                maximum=raw["inputs"][name]["range"][1],
                terms=[term(n, s) for n, s in raw["inputs"][name]["sets"].items()],
            )
            for name in INPUTS
            if name in used
        ]
        outputs = [
            fl.OutputVariable(
                name,
                minimum=raw["outputs"][name]["range"][0],
                maximum=raw["outputs"][name]["range"][1],
                aggregation=fl.Maximum(),
                defuzzifier=fl.Centroid(resolution),
                default_value=math.nan,
                terms=[term(n, s) for n, s in raw["outputs"][name]["sets"].items()],
            )
            for name in OUTPUTS
        ]
        self.engine = fl.Engine(
            "auv_planner",
            input_variables=[*crisp.values(), *inputs],
            output_variables=outputs,
            rule_blocks=[
                fl.RuleBlock(
                    "rules",
                    conjunction=fl.Minimum(),
                    implication=fl.Minimum(),
                    activation=fl.General(),
                )
            ],
        )
        block = self.engine.rule_blocks[0]
        block.rules = [fl.Rule.create(t, self.engine) for t in texts]
        self.crisp = [
            (self.engine.input_variable(k), k[:2] == "q1", STATES.index(k[3:])) for k in crisp
        ]
        self.inputs = [
            (self.engine.input_variable(n), INPUTS.index(n)) for n in INPUTS if n in used
        ]
        self.outputs = [self.engine.output_variable(n) for n in OUTPUTS]

    def evaluate(self, case: list[float]) -> list[float]:
        """Crisp (thrust, steer, ballast) for one case [q0..q6, v, depth, yaw, pitch]."""
        q = case[:7]
        i1, i2 = top_two(q)
        for var, is_q1, idx in self.crisp:
            var.value = q[idx] if idx == (i1 if is_q1 else i2) else 0.0
        for var, k in self.inputs:
            var.value = case[7 + k]
        self.engine.process()
        out = [float(np.ravel(o.value)[0]) for o in self.outputs]  # value is a 1-array
        return [0.0 if math.isnan(x) else x for x in out]


def main() -> int:
    req = json.load(sys.stdin)
    with open(req["rules"], "rb") as f:
        raw = tomllib.load(f)
    peer = Peer(raw, int(req.get("resolution", 2000)))
    outputs, eval_ns = [], []
    for case in req["cases"]:
        t0 = time.perf_counter_ns()
        out = peer.evaluate(case)
        eval_ns.append(time.perf_counter_ns() - t0)
        outputs.append(out)
    json.dump({"version": fl.__version__, "outputs": outputs, "eval_ns": eval_ns}, sys.stdout)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The quantum gap on walker2d as a design study: what the circuit can change while the actor stays quantum.

  python experiments/walker2d_design.py                           # every row, 300k steps, 5 seeds
  python experiments/walker2d_design.py --methods classical,quantum,quantum-q34 --first-seed 100 --name confirm
  python experiments/walker2d_design.py --report-only --name walker2d-design   # the committed study's report

Each row is one sweep (its seeds vmapped) that changes one thing from the default circuit (17
qubits, L = 2 re-uploading layers, CZ ring, <Z_i> readout, linear head), beside the classical
baseline; `quantum-no-entangler` is the no-entanglement control. experiments/report.py then tables each
row against the default circuit and the classical actor, with the share of the gap it closes.
Same flags as paper_walker2d.py.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from paper_walker2d import METHODS, run_paper  # noqa: E402

ROWS = {
    **METHODS,
    "quantum-L1": ["--quantum", "--n-layers", "1"],
    "quantum-L3": ["--quantum", "--n-layers", "3"],  # L >= 3 runs the light cone
    "quantum-L4": ["--quantum", "--n-layers", "4"],
    "quantum-q34": ["--quantum", "--n-qubits", "34"],  # through a linear encoder
    "quantum-q18": ["--quantum", "--n-qubits", "18"],  # an encoder at about the default's width: its share of q34's gain
    "quantum-no-entangler": ["--quantum", "--entangler", "none"],
    "quantum-zz": ["--quantum", "--readout", "zz"],  # <Z_i> and <Z_i Z_i+1>
    "quantum-critic": ["--quantum", "--quantum-critic"],
}

if __name__ == "__main__":
    raise SystemExit(run_paper("walker2d", script="walker2d_design.py", default_steps=300_000, methods=ROWS,
                               name="design", title="the quantum actor's circuit", report_args=("--baseline", "quantum"),
                               description=__doc__.split("\n\n")[0]))

"""The paper's comparison on Humanoid: classical vs quantum SAC, seeds vmapped, equal env steps.

  python experiments/paper_humanoid.py                      # 1M steps, 5 seeds per method
  python experiments/paper_humanoid.py --steps 2000000 --name humanoid-2m
  python experiments/paper_humanoid.py --report-only --name humanoid-1m     # the committed study's report

Same flags as paper_walker2d.py. Humanoid's 244-dim observation is more than the paper's 17
qubits, so `quantum` gets a linear encoder to 17 qubits and `quantum-244` one qubit per
observation (`--qubits-per-obs`); SAC settings are brax's humanoid ones (config.py). The report
says whether any policy walks (deterministic evaluation at >= 1 m/s forward).
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from paper_walker2d import METHODS, run_paper  # noqa: E402

ROWS = {**METHODS, "quantum-244": ["--quantum", "--qubits-per-obs"]}

if __name__ == "__main__":
    raise SystemExit(run_paper("humanoid", script="paper_humanoid.py", methods=ROWS))

"""The paper's comparison on Humanoid: classical vs quantum SAC, seeds vmapped, equal env steps.

  python experiments/paper_humanoid.py                      # 2M steps, 5 seeds per method
  python experiments/paper_humanoid.py --steps 500000 --seeds 3 --name humanoid-short

Same flags as paper_walker2d.py. Humanoid's 244-dim observation is more than the paper's 17
qubits, so the quantum actor gets a linear encoder to 17 qubits (`--n-qubits`,
`--qubits-per-obs` after `--` change that); SAC settings are brax's humanoid ones (config.py).
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from paper_walker2d import run_paper  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(run_paper("humanoid", script="paper_humanoid.py", default_steps=2_000_000))

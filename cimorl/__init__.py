"""cimorl: Coordination-Informed Multi-Objective RL, TorchRL-native.

Equation, section, algorithm and theorem numbers in the docstrings ("Eq. (12)", "Alg. 1",
"Sec. VI", "Theorem 2") refer to the CIMORL paper, "Sampling-Based Coordination-Informed
Multi-Objective Multi-Robot Reinforcement Learning" (README, "Citing"); ``docs/equations.md``
maps each number to the code that implements it.
"""

__version__ = "0.1.0"

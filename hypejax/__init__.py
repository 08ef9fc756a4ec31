"""hypejax: HyPE (Hypothesis Proposal and Evaluation) in JAX.

A module per HyPE stage; every stage is a pure function over pytrees.
"""

__version__ = "0.1.0"

"""The benchmarks: each module prints its figures (ratios against a baseline measured in the
same run, and the load average).

Run one from the repository root as a module, ``python -m bench.sim --varying``; the
file form ``python bench/sim.py --varying`` runs the same module (it re-executes itself
as ``python -m bench.sim``, so from the repository root too). Nothing here changes
``sys.path``: as a module, the repository root (the current directory) comes first on
it, so bench/sim.py, hil.py and drivers.py never stand for the packages of the same
names (docs/architecture.md).
"""

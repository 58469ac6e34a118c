"""Scenario data shipped with the package (read with importlib.resources).

- ``paper_patients.csv``: the three patients of Reinders et al. (IFAC 2020), Table 1, in mbar and
  L/mbar.
- ``iso_80601_2_12_pressure_control.csv``: the 21 pressure-control cases of ISO 80601-2-12 as
  listed (cmH2O, mL/cmH2O); converted to bench units by :mod:`virtual_bench.scenarios`.
- ``{adult,pediatric,baby}-effort-{5,10}.toml``: the three paper patients breathing
  spontaneously (issue 11), scenario files with an ``[effort]`` table, loaded by their names.
"""

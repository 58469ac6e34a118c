"""Campaigns: one or more designs judged across many virtual patients.

- :mod:`hil.campaign.spec`: the strict TOML campaign spec and its expansion into cases (base
  scenarios x Monte Carlo patients x variants x overrides x rise times), each case exactly the
  options of one ``hil run``.
- :mod:`hil.campaign.cases`: one case's runs and its result rows; the batch function
  :func:`hil.campaign.cases.run_batch` runs a batch in the batched kernel, or every run through
  :func:`hil.session.run_controller` (the project's one run path), the same table either way.
- :mod:`hil.campaign.kernel`: the batched kernel (numba): many runs stepped in one compiled call
  with the scalar plant's, controllers' and start-up's equations and coefficients, bit for bit;
  a run its screen of the safety monitor's conditions flags goes back to the scalar path.
- :mod:`hil.campaign.execute`: the batches on a Dask cluster (an embedded ``LocalCluster`` or
  an existing scheduler), one Parquet file per batch, resumable.
- :mod:`hil.campaign.report`: the population view (PNG figures and a markdown summary).
"""

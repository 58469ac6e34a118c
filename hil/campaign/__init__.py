"""Campaigns: one or more designs judged across many virtual patients.

- :mod:`hil.campaign.spec`: the strict TOML campaign spec and its expansion into cases (base
  scenarios x Monte Carlo patients x variants x overrides x rise times), each case exactly the
  options of one ``hil run``.
- :mod:`hil.campaign.cases`: one case's runs (every controller through
  :func:`hil.session.run_controller`, the project's one run path) and its result rows; the
  batch function :func:`hil.campaign.cases.run_batch` is the seam where a batched kernel would
  plug in.
- :mod:`hil.campaign.execute`: the batches on a Dask cluster (an embedded ``LocalCluster`` or
  an existing scheduler), one Parquet file per batch, resumable.
- :mod:`hil.campaign.report`: the population view (PNG figures and a markdown summary).
"""

"""The pipeline framework: what every stage obeys, and the table that runs them.

- :mod:`~mvs_cli.pipeline.lifecycle`: a stage's declaration (:class:`Stage`) and the one
  lifecycle (check inputs, fingerprint, skip, run, record, forget what read the old outputs);
- :mod:`~mvs_cli.pipeline.runner`: the pipeline table (``STAGES``), ``run_pipeline`` and
  ``pipeline_status``;
- :mod:`~mvs_cli.pipeline.summary`: the key counts, the summary of ``mvs run`` and the state
  table of ``mvs info``.

What a stage records, typed, is :mod:`mvs_cli.records`: the workspace, below this package,
reads and writes the manifest. Stage modules (:mod:`mvs_cli.stages`) import the lifecycle;
only the runner imports them, and nothing below this package imports it. This module imports
nothing, so that a stage module importing the lifecycle does not pull in the table.
"""

"""Pipeline stages: each module declares its stage (``STAGE``) and has ``run(...) ->
StageResult``; the CLI (:mod:`mvs_cli.cli`) only adapts."""

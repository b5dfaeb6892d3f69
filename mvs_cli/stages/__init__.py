"""Pipeline stages: each module has ``run(...) -> StageResult``; ``cli.py`` only adapts."""

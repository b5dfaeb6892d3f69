"""The presets (``fast``, ``default``, ``high``): YAML overrides of the config defaults.

This folder is installed as the package ``mvs_cli.presets``; :func:`mvs_cli.config.load_config`
reads the files through ``importlib.resources``.
"""

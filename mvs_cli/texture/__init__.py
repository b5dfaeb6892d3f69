"""The textured model (``mvs texture``): UV atlas (:mod:`~mvs_cli.texture.atlas`), a photo per
face and seam levelling (:mod:`~mvs_cli.texture.views`), baking (:mod:`~mvs_cli.texture.bake`),
the whole and its files (:mod:`~mvs_cli.texture.model`)."""

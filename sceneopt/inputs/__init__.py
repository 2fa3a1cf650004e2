"""Inputs of ``sceneopt run``: a set of images of one scene (``sceneopt.inputs.images``)."""

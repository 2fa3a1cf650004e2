"""The whole job's stages, one module each; ``sceneopt.runner`` only orchestrates them.

- ``sceneopt.job.inputs``: everything a run reads, loaded and checked before any work, and the
  fingerprint of every file a stage reads;
- ``sceneopt.job.estimate``: 2D detections and one pose distribution per detection, image by image;
- ``sceneopt.job.fuse``: problems built, solved and resumed (shared by ``sceneopt run`` and
  ``sceneopt optimize``);
- ``sceneopt.job.outputs``: BOP19 estimates, scores and the run folder's files (one recording writer).
"""

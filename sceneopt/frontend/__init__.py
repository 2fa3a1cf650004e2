"""The front-end: from pose distributions to scene problems, and re-association after a solve.

``components`` (distributions -> mixture components), ``association`` (known cameras),
``ransac`` + ``initialization`` (unknown cameras), ``symmetric_distance``, ``validation``,
``problems`` (``build_problems``), ``reassociation``, ``options``. numpy/scipy only: no gtsam.
"""

"""The factor graph and its solvers: mixture factors (``factors/``), the graph ``layout``, the
vectorised ``mixture_terms``, ``levenberg_marquardt`` (own sparse LM), ``solver`` (batch:
``solve_scene``), ``incremental`` (iSAM2) and ``estimate_report`` (solution -> ``SceneEstimate``)."""

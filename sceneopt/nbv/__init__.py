"""Next best view: where the next picture of a scene adds the most information (``docs/next_view.md``).

- :mod:`sceneopt.nbv.candidates`: candidate cameras (a sphere band around the scene, or a JSON file);
- :mod:`sceneopt.nbv.modes`: each object's competing modes in the world, with their posteriors;
- :mod:`sceneopt.nbv.visibility`: the visible fraction of each object from a camera (ray casting);
- :mod:`sceneopt.nbv.information`: mode separation (silhouettes) and Fisher information (corners);
- :mod:`sceneopt.nbv.rank`: the expected gain per candidate and the greedy choice of k views.
"""

from sceneopt.nbv.candidates import Candidate, default_candidates, read_candidates, scene_frame
from sceneopt.nbv.rank import ObjectTerm, RankedView, Ranking, next_best_views, rank_views

__all__ = [
    "Candidate",
    "ObjectTerm",
    "RankedView",
    "Ranking",
    "default_candidates",
    "next_best_views",
    "rank_views",
    "read_candidates",
    "scene_frame",
]

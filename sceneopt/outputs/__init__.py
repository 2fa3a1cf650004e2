"""What a run writes and prints: ``export`` (scene.json, results.csv rows), ``viz`` (the rerun
recording and viewer), ``report`` (the summary table of ``sceneopt optimize``)."""

"""Applications on top of the pipeline: the main job (:mod:`.demo`), the benchmark, the pictures
(:mod:`.viz`), the fixed-camera coverage study and the statistics they report."""

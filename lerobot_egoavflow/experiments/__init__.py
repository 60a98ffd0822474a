"""Applications on top of the pipeline: the main job (:mod:`.demo`), the benchmark and its statistics
(:mod:`.benchmark`), the pictures (:mod:`.viz`) and the fixed-camera coverage study (:mod:`.coverage`)."""

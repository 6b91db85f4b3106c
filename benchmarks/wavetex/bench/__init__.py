"""The benchmark toolbox: every benchmark is a module run as ``python -m
wavetex.bench.<name>`` (``wavetex bench`` runs the report's sections, :mod:`.cli`), each
printing a table and writing JSON (by default into benchmarks/results/ of the checkout).

Shared parts, one of each: :mod:`.probe` (machine, package versions, commit, load
averages, GL renderer), :mod:`.baselines` (BCn, ZFP, JPEG 2000, SVD, resampling: what a
user would pick instead of wavetex), :mod:`.datasets` (the shared data and synthetic
data), :mod:`.harness` (options, timing, the container cache, writing results). Errors
are the library's own (:mod:`wavetex.encoder.metrics`)."""

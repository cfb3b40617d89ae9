"""The demo's stage closures: each ``*_stage(...)`` returns ``run(folder) -> metrics`` for
`cached_stage`. `data`: episodes, merged stores, ground truth; `training`: world model,
margins, calibration, values, diffusion policy; `filters`: the closed-loop evaluations and the
filter-latency bench."""

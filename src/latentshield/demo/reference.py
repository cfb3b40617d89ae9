"""The papers' reported numbers the report sets beside ours (/work/shared/design/TARGETS.md)."""

#: anysafe Table III: minimum distance to the constraint and safe rate per calibration radius.
PAPER_CALIBRATION = {0.3: {"min_distance": 0.377, "safe_rate": 0.908},
                     0.4: {"min_distance": 0.477, "safe_rate": 0.880},
                     0.5: {"min_distance": 0.569, "safe_rate": 0.924}}
#: latent-cbf Table 8 (F1, smoothness mean ± std over 100 nominal trajectories).
PAPER_MARGINS = {"classifier": (0.981, 1.2, 0.76), "gp": (0.991, 0.17, 0.065)}
#: latent-cbf Table 1 / 9: (filter, value, α) → (override mean, std, safety rate).
PAPER_FILTERS = {("least_restrictive", "nogp", None): (1.5, 1.1, 0.97),
                 ("least_restrictive", "gp", None): (2.0, 1.3, 1.00),
                 ("sampled_cbf", "nogp", 0.95): (1.3, 1.0, 0.97),
                 ("sampled_cbf", "gp", 0.95): (1.1, 0.9, 1.00),
                 ("sampled_cbf", "gp", 0.7): (1.3, 1.1, 1.00),
                 ("none", "gp", None): (None, None, 0.41)}
#: anysafe Table I rows: FPR, recall, precision, F1, balanced accuracy, safe rate.
PAPER_VALUES = {"AnySafe": (0.082, 0.966, 0.977, 0.971, 0.942, 0.924),
                "latent, fixed classifier": (0.041, 0.971, 0.988, 0.980, 0.965, 0.908)}

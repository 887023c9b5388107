"""The paper's reference figures (Tables I-V, Sec. III-A/B), the volume scale of its SFA, and its
experiments by name (``EXPERIMENTS``: robot and description)."""

from collections.abc import Iterable

VOLUME_MAX_ML = 5.0  # 100 % inflation of the paper's SFA (*assumed*: 60 % = 3.0 ml)

# Paper Table II: SFA steady-state error (N) by initial inflation (%) and demand (N).
PAPER_TABLE_II = {
    50: {0.0: 0.48, 2.0: 0.20, 4.0: 0.13, 6.0: 0.74},
    60: {0.0: 0.67, 2.0: 0.36, 4.0: 0.26, 6.0: 0.59},
    70: {0.0: 0.27, 2.0: 0.35, 4.0: 0.18, 6.0: 0.61},
    80: {0.0: 0.93, 2.0: 0.55, 4.0: 0.18, 6.0: 1.02},
}
# Paper Tables III-V: SEE steady-state error (mean N) by inflation, axis and demand.
PAPER_SEE = {
    "x": {
        50: {-5.0: 1.66, -2.5: 0.98, 0.0: 0.47, 2.5: 0.55, 5.0: 1.56},
        60: {-5.0: 1.52, -2.5: 0.94, 0.0: 0.36, 2.5: 0.84, 5.0: 1.12},
        70: {-5.0: 1.53, -2.5: 0.89, 0.0: 0.31, 2.5: 0.65, 5.0: 1.11},
        80: {-5.0: 1.56, -2.5: 0.57, 0.0: 0.39, 2.5: 0.72, 5.0: 0.73},
    },
    "y": {
        50: {-5.0: 1.05, -2.5: 0.80, 0.0: 0.43, 2.5: 0.57, 5.0: 0.57},
        60: {-5.0: 1.39, -2.5: 0.78, 0.0: 0.41, 2.5: 0.56, 5.0: 0.60},
        70: {-5.0: 1.45, -2.5: 0.96, 0.0: 0.35, 2.5: 0.73, 5.0: 0.82},
        80: {-5.0: 0.87, -2.5: 0.40, 0.0: 0.37, 2.5: 0.43, 5.0: 0.36},
    },
    "z": {
        50: {0.0: 0.59, 3.75: 0.72, 7.5: 1.10, 11.25: 1.54, 15.0: 2.10},
        60: {0.0: 0.56, 3.75: 0.66, 7.5: 1.02, 11.25: 1.32, 15.0: 1.64},
        70: {0.0: 0.48, 3.75: 0.65, 7.5: 0.91, 11.25: 1.24, 15.0: 1.54},
        80: {0.0: 0.49, 3.75: 0.65, 7.5: 0.82, 11.25: 1.00, 15.0: 1.11},
    },
}

# Paper Table I: (volume %, sigma(x) mm, sigma(P) kPa) over 500 repetitions in random order.
PAPER_TABLE_I = [
    (0.0, 0.15, 3.12),
    (14.29, 0.22, 3.81),
    (28.57, 0.25, 4.02),
    (42.90, 0.29, 4.01),
    (57.14, 0.24, 3.30),
    (71.43, 0.19, 2.49),
    (85.71, 0.14, 2.01),
    (100.0, 0.12, 0.88),
]
PAPER_TABLE_I_MEAN = (0.20, 2.95)  # sigma(x) mm, sigma(P) kPa
# Paper Sec. III-A/B, (mean, std) of |f_est - f_true| in N; the rest is in its figures only.
PAPER_STATIC_N = {"all": (0.15, 0.18), 2.0: (0.18, 0.11), 6.0: (0.26, 0.36)}
PAPER_QUASI_STATIC_N = {"all": (0.56, 0.66), 0.0: (0.39, 0.53), 6.0: (0.77, 0.94)}
PAPER_TABLE_II_MEAN = (0.47, 0.24)
TABLE_I_LEVELS_PCT = tuple(100.0 * k / 7 for k in range(8))


def paper_mean(rows: Iterable[dict[float, float]]) -> float:
    """The paper's mean over every cell of some rows (demand -> error) of a step table."""
    cells = [e for row in rows for e in row.values()]
    return sum(cells) / len(cells)


#: The experiments by name: the robot each runs on ("sfa" or "see") and what it measures.
EXPERIMENTS: dict[str, tuple[str, str]] = {
    "repeatability": ("sfa", "Table I: sigma(P) after random volume changes (500 visits)"),
    "static": ("sfa", "static sensing: loads of 2/4/6 N at 50..100 % inflation"),
    "quasi-static": ("sfa", "quasi-static sensing: 100 random poses with 0/2/4/6 N"),
    "sfa-steps": ("sfa", "Table II: SFA force steps at 50..80 % inflation"),
    "see-steps": ("see", "Tables III-V: SEE force steps in x, y, z at 50..80 % inflation"),
}

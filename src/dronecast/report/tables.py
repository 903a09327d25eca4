"""Results → tables in the paper's Table 1 layout (Markdown)."""

from __future__ import annotations

METHOD_ROWS = {
    "cv_kalman": ("CV Opt. Kalman", "Boxes"),
    "ca_kalman": ("CA Opt. Kalman", "Boxes"),
    "last_four": ("CV Lin. Approx.", "Last 4 boxes"),
    "centre_kalman": ("Centre Kalman", "Box centers"),
    "rpm_kalman": ("Centre Kalman+RPM", "Box centers+RPM"),
    "linear": ("Lin. Regr.→Acc", "FS center pos+vel"),
    "mlp": ("MLP→Acc", "Boxes+FS"),
    "cnn-ef": ("CNN→Acc", "EF+Boxes+FS"),
    "cnn-cstr": ("CNN→Acc", "CSTR+Boxes+FS"),
    "lstm": ("LSTM (FRED's)", "Boxes"),
    "transformer": ("Transformer (FRED's)", "Boxes"),
    "cnn-transformer": ("CNN+Transformer (FRED's)", "EF+Boxes"),
}


# Published numbers of the other systems, each under its own protocol (docs/protocol.md, Reported by the
# paper): (system, inputs, {horizon: (ADE/FDE_BB, ADE/FDE_C, mIoU)}, source); "—" where the paper gives none
QUOTED_ROWS = (
    ("Box Centers+RPM (Kalman)", "Box centers+RPM",
     {"0.4": ("—", "15.35/34.85", "—"), "0.8": ("—", "31.16/77.76", "—")}, "Hari Prasanth et al. 2026"),
    ("Linear extrapolation", "Box centers",
     {"0.4": ("—", "16.45/32.90", "—"), "0.8": ("—", "37.93/83.32", "—")}, "Hari Prasanth et al. 2026"),
    ("CNN+Transformer", "EF+Boxes",
     {"0.4": ("48.46/66.67", "—", "0.284"), "0.8": ("72.85/119.60", "—", "0.206")}, "Magrini et al. 2025"),
)


def method_row(method: str) -> tuple[str, str]:
    """(label, inputs) of a result key in a table; a row behind the outcome gate ``<row>_gated`` is
    its row's, marked."""
    base = method.removesuffix("_gated")
    label, inputs = METHOD_ROWS.get(base, (base, ""))
    return (f"{label}, outcome-gated", inputs) if method != base else (label, inputs)


def quoted_markdown() -> str:
    """The other systems' published rows, as quoted (their protocols, splits and targets, not ours)."""
    head = ["Method (quoted)", "Inputs", "400 ms (ADE/FDE)_BB", "400 ms (ADE/FDE)_C", "400 ms mIoU",
            "800 ms (ADE/FDE)_BB", "800 ms (ADE/FDE)_C", "800 ms mIoU", "Source"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, inputs, cells, source in QUOTED_ROWS:
        lines.append("| " + " | ".join([name, inputs, *cells["0.4"], *cells["0.8"], source]) + " |")
    return ("Quoted from their papers, under their own protocols, splits and forecast targets: not comparable "
            "cell by cell with the rows above, which dronecast measured on one set of windows (docs/peers.md).\n\n"
            + "\n".join(lines) + "\n")


def _metric_cells(m: dict) -> list[str]:
    return [f"{m['ade_bb_px']:.2f}/{m['fde_bb_px']:.2f}", f"{m['ade_center_px']:.2f}/{m['fde_center_px']:.2f}",
            f"{m['miou']:.3f}"]


def table1_markdown(results: dict[str, dict[str, dict]], sensor_px: tuple[int, int]) -> str:
    """One row per method: (ADE/FDE)_BB, (ADE/FDE)_C and mIoU per horizon, in px of ``sensor_px``."""
    horizons = sorted(results, key=float)
    head = ["Method", "Inputs"]
    for h in horizons:
        ms = int(round(float(h) * 1000))
        head += [f"{ms} ms (ADE/FDE)_BB", f"{ms} ms (ADE/FDE)_C", f"{ms} ms mIoU"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    methods = list(results[horizons[0]])
    for method in methods:
        cells = list(method_row(method))
        for h in horizons:
            cells += _metric_cells(results[h][method])
        lines.append("| " + " | ".join(cells) + " |")
    n = results[horizons[0]][methods[0]]["windows"]
    return "\n".join(lines) + f"\n\n{n} windows; ADE/FDE in px at {sensor_px[0]}×{sensor_px[1]}.\n"


def checkpoints_markdown(results: dict[str, dict[str, dict]]) -> str:
    """Which epoch each learned row kept, per horizon (methods whose metrics carry a ``checkpoint``),
    with the rows that kept epoch 0 named: a residual row's is the CV filter itself, a sequence
    model's holds the last box."""
    horizons = sorted(results, key=float)
    rows = [m for m in results[horizons[0]] if "checkpoint" in results[horizons[0]][m]]
    if not rows:
        return ""
    lines = ["| Method | " + " | ".join(f"{round(float(h) * 1000)} ms: epoch kept" for h in horizons) + " |",
             "|" + "---|" * (len(horizons) + 1)]
    tied, held = [], []
    for row in rows:
        cells = []
        for h in horizons:
            c = results[h][row]["checkpoint"]
            cv = c.get("untrained", "cv") == "cv"
            cells.append(f"{c['epoch']} of {c['epochs']}" + ((" (= CV)" if cv else " (holds the last box)")
                                                             if c["epoch"] == 0 else ""))
            if c["epoch"] == 0:
                (tied if cv else held).append(f"{METHOD_ROWS.get(row, (row,))[0]} at {round(float(h) * 1000)} ms")
        lines.append(f"| {METHOD_ROWS.get(row, (row,))[0]} | " + " | ".join(cells) + " |")
    note = ("Each run keeps the epoch with the lowest train-eval J; epoch 0 is the untrained model: a residual "
            "row's residual is then zero, so its forecasts are the CV filter's own (FRED's sequence models hold "
            "the last box).")
    if tied:
        note += f" Tied with CV by construction: {', '.join(tied)} (no epoch lowered train-eval J)."
    if held:
        note += f" Holding the last box (no epoch lowered train-eval J): {', '.join(held)}."
    return "\n".join(lines) + "\n\n" + note + "\n"


UNCERTAINTY_COLUMNS = (("nll_center", "NLL_C", "{:.2f}"), ("cover50_center", "50 % C", "{:.1%}"),
                       ("cover90_center", "90 % C", "{:.1%}"), ("cover90_corners", "90 % corners", "{:.1%}"),
                       ("radius90_center_px", "r90_C px", "{:.1f}"), ("crps_center_px", "CRPS_C px", "{:.2f}"))


def uncertainty_markdown(results: dict[str, dict[str, dict]], calibrated_on: str | None = "train-eval") -> str:
    """Table 1's companion: per method and horizon, the NLL of the true centre, the share of true
    centres inside the 50 / 90 % regions and of corners inside their 90 % intervals, the 90 %
    region's radius and the CRPS (methods without a complete uncertainty are left out)."""
    horizons = sorted(results, key=float)
    methods = [m for m in results[horizons[0]] if "nll_center" in results[horizons[0]][m]]
    head = ["Method", "Inputs"]
    for h in horizons:
        ms = int(round(float(h) * 1000))
        head += [f"{ms} ms {name}" for _, name, _ in UNCERTAINTY_COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for method in methods:
        cells = list(method_row(method))
        for h in horizons:
            cells += [fmt.format(results[h][method][key]) for key, _, fmt in UNCERTAINTY_COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    how = f"calibrated on {calibrated_on}" if calibrated_on else "the methods' own spread, not calibrated"
    return ("\n".join(lines) + f"\n\nUncertainty, {how}: NLL of the true centre (px², lower is "
            "better); coverage of the nominal 50 / 90 % centre regions and 90 % corner intervals (90 % is the "
            "target); r90: radius of a circle with the 90 % region's area; CRPS of cx and cy (px).\n")


def table1_latex(results: dict[str, dict[str, dict]]) -> str:
    """The same table as a LaTeX tabular in the paper's layout (booktabs)."""
    horizons = sorted(results, key=float)
    methods = list(results[horizons[0]])
    cols = "ll" + "ccc" * len(horizons)
    head = " & ".join(f"\\multicolumn{{3}}{{c}}{{{round(float(h) * 1000)} ms}}" for h in horizons)
    sub = " & ".join(["(ADE/FDE)$_{BB}$ & (ADE/FDE)$_{C}$ & mIoU"] * len(horizons))
    lines = [f"\\begin{{tabular}}{{{cols}}}", "\\toprule", f" & & {head} \\\\", f"Method & Inputs & {sub} \\\\",
             "\\midrule"]
    for method in methods:
        label, inputs = method_row(method)
        cells = [label.replace("→", "$\\rightarrow$"), inputs]
        for h in horizons:
            cells += _metric_cells(results[h][method])
        lines.append(" & ".join(cells) + " \\\\")
    lines += ["\\bottomrule", "\\end{tabular}"]
    return "\n".join(lines) + "\n"


def table2_rows(stats: dict[str, dict[str, dict]]) -> list[list[str]]:
    """Rows (split, mean |ρ| before → after, R² before → after) from ``{part: {"before": p, "after": p}}``."""
    rows = []
    for part, s in stats.items():
        after = s.get("after")
        rho = f"{s['before']['mean_abs_rho']:.3f}" + (f" → {after['mean_abs_rho']:.3f}" if after else "")
        r2 = f"{s['before']['mean_r2']:.3f}" + (f" → {after['mean_r2']:.3f}" if after else "")
        rows.append([part, rho, r2])
    return rows


def table2_markdown(stats: dict[str, dict[str, dict]]) -> str:
    """Table 2: motion-prior predictability before → after decorrelation, per split part."""
    lines = ["| Split | mean \\|ρ\\| | R² |", "|---|---|---|"]
    lines += ["| " + " | ".join(r) + " |" for r in table2_rows(stats)]
    return "\n".join(lines) + "\n"


def table2_latex(stats: dict[str, dict[str, dict]]) -> str:
    lines = ["\\begin{tabular}{lcc}", "\\toprule", "Split & mean $|\\rho|$ & $R^2$ \\\\", "\\midrule"]
    lines += [" & ".join(c.replace("→", "$\\rightarrow$") for c in r) + " \\\\" for r in table2_rows(stats)]
    return "\n".join([*lines, "\\bottomrule", "\\end{tabular}"]) + "\n"


METRIC_COLUMNS = (("ade_bb_px", "ADE_BB"), ("fde_bb_px", "FDE_BB"), ("ade_center_px", "ADE_C"),
                  ("fde_center_px", "FDE_C"), ("miou", "mIoU"))


def relative_change(value: dict, reference: dict) -> dict[str, float]:
    """Relative change in % per metric; positive means worse (higher error, lower IoU)."""
    out = {}
    for key, _ in METRIC_COLUMNS:
        ref = reference[key]
        change = (value[key] - ref) / ref * 100 if ref else 0.0
        out[key] = -change if key == "miou" else change
    return out


def relative_rows(entries: list[tuple[str, str, dict, dict]]) -> list[list[str]]:
    """(horizon label, row label, value, reference) → cells "value (±x%)"."""
    rows = []
    for horizon, label, value, reference in entries:
        change = relative_change(value, reference)
        cells = [horizon, label]
        for key, _ in METRIC_COLUMNS:
            digits = 3 if key == "miou" else 2
            cells.append(f"{value[key]:.{digits}f} ({change[key]:+.1f}%)")
        rows.append(cells)
    return rows


def relative_markdown(entries: list[tuple[str, str, dict, dict]]) -> str:
    head = ["Horizon", "Inputs"] + [name for _, name in METRIC_COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in relative_rows(entries)]
    return "\n".join(lines) + "\n"


def relative_latex(entries: list[tuple[str, str, dict, dict]]) -> str:
    head = "Horizon & Inputs & ADE$_{BB}$ & FDE$_{BB}$ & ADE$_{C}$ & FDE$_{C}$ & mIoU \\\\"
    lines = ["\\begin{tabular}{llccccc}", "\\toprule", head, "\\midrule"]
    lines += [" & ".join(c.replace("%", "\\%") for c in r) + " \\\\" for r in relative_rows(entries)]
    return "\n".join([*lines, "\\bottomrule", "\\end{tabular}"]) + "\n"

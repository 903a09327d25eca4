"""The paper's claims about its tables, checked against the tables a reproduction measured.

Each claim is stated as the paper makes it (on FRED) and judged on ADE_C unless it names another
metric; the verdict says only whether the measured ordering agrees, with the numbers behind it.
Claims about rows that were not run are left out.
"""

from __future__ import annotations

from dataclasses import dataclass

EVENT_ROWS = ("cnn-ef", "cnn-cstr")
BOX_ROWS = ("linear", "mlp")


@dataclass(frozen=True)
class Claim:
    """One claim of the paper, whether the measured tables agree, and the measured numbers."""

    text: str
    holds: bool
    measured: str


def _ms(h: str) -> str:
    return f"{round(float(h) * 1000)} ms"


def _ade(m: dict) -> float:
    return m["ade_center_px"]


def _better(rows: dict[str, dict], a: str, b: str, text: str, h: str, lowest: float = 0.0) -> list[Claim]:
    """The claim that row ``a`` has a lower ADE_C than row ``b``, by a ratio not below ``lowest``
    (none when either was not run)."""
    if a not in rows or b not in rows:
        return []
    ratio = _ade(rows[a]) / _ade(rows[b])
    return [Claim(f"{text} ({_ms(h)})", lowest <= ratio < 1.0,
                  f"ADE_C {_ade(rows[a]):.2f} vs {_ade(rows[b]):.2f} px (ratio {ratio:.3f})")]


def table1_claims(table1: dict[str, dict[str, dict]]) -> list[Claim]:
    """Orderings of Table 1: CA slightly below CV, linear < CV, mlp < linear, event rows < mlp,
    last-four's boxes worse than CV's."""
    out = []
    for h, rows in sorted(table1.items(), key=lambda kv: float(kv[0])):
        out += _better(rows, "ca_kalman", "cv_kalman", "the CA filter is only slightly better than the CV filter "
                       "(ADE_C ratio 0.95–1; FRED: 0.99)", h, lowest=0.95)
        out += _better(rows, "linear", "cv_kalman", "the linear residual improves on the CV filter", h)
        out += _better(rows, "mlp", "linear", "the MLP residual improves on the linear one", h)
        for row in EVENT_ROWS:
            out += _better(rows, row, "mlp", f"{row} improves on the MLP residual", h)
        if "last_four" in rows and "cv_kalman" in rows:
            lf, cv = rows["last_four"], rows["cv_kalman"]
            holds = lf["ade_bb_px"] > cv["ade_bb_px"] and lf["miou"] < cv["miou"]
            out.append(Claim(f"last-four has worse box ADE and mIoU than the CV filter ({_ms(h)})", holds,
                             f"ADE_BB {lf['ade_bb_px']:.2f} vs {cv['ade_bb_px']:.2f} px, mIoU {lf['miou']:.3f} vs "
                             f"{cv['miou']:.3f}"))
    return out


def table2_claims(table2: dict[str, dict]) -> list[Claim]:
    """Decorrelation cuts mean |ρ| and R² by an order of magnitude (FRED: 16× and 80×)."""
    out = []
    for part, s in table2.items():
        before, after = s["before"], s.get("after")
        if after is None:
            continue
        for key, name in (("mean_abs_rho", "mean |ρ|"), ("mean_r2", "R²")):
            holds = after[key] * 10 <= before[key]
            out.append(Claim(f"decorrelation cuts {name} of the {part} split tenfold or more", holds,
                             f"{before[key]:.3f} → {after[key]:.3f}"))
    return out


def table3_claims(table3: dict[str, dict[str, tuple[dict, dict]]]) -> list[Claim]:
    """Trained on the decorrelated half, learned rows do worse on the canonical test than trained on
    the random half (``table3[h][row] = (decorrelated-trained, random-trained)``)."""
    out = []
    for h, rows in sorted(table3.items(), key=lambda kv: float(kv[0])):
        learned = {r: v for r, v in rows.items() if r in BOX_ROWS + EVENT_ROWS}
        if not learned:
            continue
        worse = [r for r, (dec, ran) in learned.items() if _ade(dec) > _ade(ran)]
        detail = ", ".join(f"{r} {100 * (_ade(d) / _ade(ra) - 1):+.1f} %" for r, (d, ra) in learned.items())
        out.append(Claim(f"learned rows trained on the decorrelated half are worse on the canonical test than "
                         f"trained on the random half ({_ms(h)})", len(worse) == len(learned), f"ADE_C {detail}"))
    return out


def table4_claims(table4: dict[str, dict[tuple[str, str], tuple[dict, dict]]]) -> list[Claim]:
    """On the decorrelated test subset (``table4[h][(row, training)] = (on decorrelated test, on canonical
    test)``): canonical-trained rows often lose to decorrelated-trained ones at 800 ms, the box-only rows
    lose accuracy on the decorrelated test, and the event rows stay ahead of the box-only rows."""
    out = []
    for h, entries in sorted(table4.items(), key=lambda kv: float(kv[0])):
        rows = sorted({r for r, _ in entries if r in BOX_ROWS + EVENT_ROWS})
        pairs = [(r, entries[(r, "canonical")][0], entries[(r, "decorrelated")][0]) for r in rows
                 if (r, "canonical") in entries and (r, "decorrelated") in entries]
        if pairs and float(h) > 0.6:
            worse = [r for r, can, dec in pairs if _ade(can) > _ade(dec)]
            out.append(Claim(f"on the decorrelated test, canonical-trained rows are mostly worse than "
                             f"decorrelated-trained ones ({_ms(h)})", 2 * len(worse) > len(pairs),
                             ", ".join(f"{r} {_ade(c):.2f} vs {_ade(d):.2f} px" for r, c, d in pairs)))
        box_rows = [(r, *entries[(r, "canonical")]) for r in BOX_ROWS if (r, "canonical") in entries]
        if box_rows:
            out.append(Claim(f"box-only rows trained on canonical data do worse on the decorrelated test than on the "
                             f"canonical test ({_ms(h)})", all(_ade(d) > _ade(c) for _, d, c in box_rows),
                             ", ".join(f"{r} ADE_C {100 * (_ade(d) / _ade(c) - 1):+.1f} %" for r, d, c in box_rows)))
        for training in ("canonical", "decorrelated"):
            event = [_ade(entries[(r, training)][0]) for r in EVENT_ROWS if (r, training) in entries]
            boxes = [_ade(entries[(r, training)][0]) for r in BOX_ROWS if (r, training) in entries]
            if event and boxes:
                out.append(Claim(f"on the decorrelated test, the event rows stay ahead of the box-only rows "
                                 f"({training} training, {_ms(h)})", max(event) < min(boxes),
                                 f"ADE_C event rows {', '.join(f'{v:.2f}' for v in event)} vs box-only "
                                 f"{', '.join(f'{v:.2f}' for v in boxes)} px"))
    return out


def claims_markdown(claims: list[Claim], dataset: str) -> str:
    """Two lists: where the measured orderings differ from the paper's claims, and where they agree."""
    differ = [c for c in claims if not c.holds]
    agree = [c for c in claims if c.holds]
    lines = [f"Measured on {dataset}; the paper's claims are about FRED.", "",
             f"**Where the measurements differ from the paper ({len(differ)} of {len(claims)}):**", ""]
    lines += [f"- {c.text}: not here ({c.measured})" for c in differ] or ["- none"]
    lines += ["", f"**Where they agree ({len(agree)} of {len(claims)}):**", ""]
    lines += [f"- {c.text} ({c.measured})" for c in agree] or ["- none"]
    return "\n".join(lines) + "\n"

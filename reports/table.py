"""Material tables like Table 1 of Narasimhan et al. (2006): σt, σa (and σs) and g per
channel with the amount of material used, each with its standard deviation, plus the
dipole-BSSRDF quantities of ``reports.quantities`` (their uncertainty propagated through
the same posterior draws). Formats: csv and json (machine-readable, read back by
``read_table``), Markdown and LaTeX (for people)."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np

from model.errors import InputError
from model.estimates import MediumEstimate, draw_std

from .quantities import QUANTITIES, bssrdf_quantities

__all__ = ["table_rows", "format_table", "read_table", "COLUMNS", "FORMATS"]

BASIC = ("sigma_t", "sigma_a", "sigma_s", "g")
COLUMNS = BASIC + QUANTITIES
FORMATS = ("csv", "md", "latex", "json")
_LABELS = {"sigma_t": "σt", "sigma_a": "σa", "sigma_s": "σs", "g": "g", "sigma_s_reduced": "σ's",
           "sigma_t_reduced": "σ't", "albedo_reduced": "α'", "sigma_tr": "σtr", "diffuse_mfp": "ℓd (mm)",
           "transport_mfp": "ℓ'u (mm)", "Rd": "Rd"}
_LATEX = {"sigma_t": r"$\sigma_t$", "sigma_a": r"$\sigma_a$", "sigma_s": r"$\sigma_s$", "g": r"$g$",
          "sigma_s_reduced": r"$\sigma_s'$", "sigma_t_reduced": r"$\sigma_t'$", "albedo_reduced": r"$\alpha'$",
          "sigma_tr": r"$\sigma_{tr}$", "diffuse_mfp": r"$\ell_d$ (mm)", "transport_mfp": r"$\ell_u'$ (mm)",
          "Rd": r"$R_d$"}


def table_rows(estimates: list[MediumEstimate], natural: bool = False, eta: float = 1.3) -> list[dict]:
    """One row per material and channel: amount, and value and std of every column."""
    rows = []
    for est in estimates:
        e = est.natural() if natural else est
        conc = est.concentration or {}
        for c, ch in enumerate(e.channels):
            d = e.draws[c]
            q = {"sigma_t": d[:, 0] + d[:, 1], "sigma_a": d[:, 0], "sigma_s": d[:, 1], "g": d[:, 2]}
            q.update(bssrdf_quantities(d[:, 0], d[:, 1], d[:, 2], eta))
            row = {"material": est.name, "volume_ml": conc.get("volume_ml", math.nan),
                   "total_ml": conc.get("total_ml", math.nan), "concentration": "natural" if natural else "measured",
                   "channel": ch}
            for key in COLUMNS:
                x = np.asarray(q[key], float)
                finite = x[np.isfinite(x)]
                row[key] = float(np.median(finite)) if finite.size else math.inf
                row[f"{key}_std"] = draw_std(finite, row[key])
            rows.append(row)
    return rows


def _pm(v: float, s: float) -> str:
    if not math.isfinite(v):
        return "∞"
    if s <= 0:
        return f"{v:.4g}"
    return f"{v:.4g} ± {s:.2g}"


def format_table(rows: list[dict], fmt: str, eta: float = 1.3) -> str:
    if fmt not in FORMATS:
        raise InputError(f"--format: {fmt!r} is not one of {', '.join(FORMATS)}")
    keys = ["material", "volume_ml", "total_ml", "concentration", "channel"]
    if fmt == "csv":
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=keys + [k for c in COLUMNS for k in (c, f"{c}_std")],
                                lineterminator="\n")
        writer.writeheader()
        for r in rows:
            writer.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
        return buf.getvalue()
    if fmt == "json":
        return json.dumps({"units": "coefficients 1/mm, lengths mm", "eta": eta, "columns": list(COLUMNS),
                           "rows": rows}, indent=2, allow_nan=True) + "\n"
    if fmt == "md":
        head = ["material", "ml", "ch"] + [_LABELS[c] for c in COLUMNS]
        lines = [f"Coefficients in 1/mm; dipole quantities for η = {eta:g}.", "",
                 "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for r in rows:
            cells = [r["material"], f"{r['volume_ml']:g}", r["channel"]] + [_pm(r[c], r[f"{c}_std"]) for c in COLUMNS]
            lines.append("| " + " | ".join(cells) + " |")
        return "\n".join(lines) + "\n"
    # LaTeX
    head = ["Material", "ml", "ch"] + [_LATEX[c] for c in COLUMNS]
    lines = [r"\begin{tabular}{lrl" + "r" * len(COLUMNS) + "}", r"\hline", " & ".join(head) + r" \\", r"\hline"]
    for r in rows:
        cells = [_latex_escape(r["material"]), f"{r['volume_ml']:g}", r["channel"]]
        cells += [_pm(r[c], r[f"{c}_std"]).replace("±", r"$\pm$").replace("∞", r"$\infty$") for c in COLUMNS]
        lines.append(" & ".join(cells) + r" \\")
    lines += [r"\hline", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def _latex_escape(text: str) -> str:
    for a, b in (("\\", r"\textbackslash{}"), ("&", r"\&"), ("%", r"\%"), ("_", r"\_"), ("#", r"\#")):
        text = text.replace(a, b)
    return text


def read_table(path: str | Path) -> list[dict]:
    """Read a csv or json table written by ``format_table`` back into rows."""
    p = Path(path)
    text = p.read_text()
    if p.suffix.lower() == ".json":
        return json.loads(text)["rows"]
    rows = []
    for r in csv.DictReader(io.StringIO(text)):
        rows.append({k: (v if k in ("material", "concentration", "channel") else float(v)) for k, v in r.items()})
    return rows

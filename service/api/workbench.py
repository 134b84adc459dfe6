"""The pointing workbench behind ``POST /fit``, ``/suggest``, ``/diagnose`` and ``/models``.

The same numerics and the same option semantics as the command line (docs/design.md section 6):
observations as a CSV body (or JSON rows, or a stored set), ``preset``/``terms`` resolved by
:func:`service.pointing.terms.resolve_codes`, masks by index, ``auto_mask`` with the MAD rule,
and the JSON objects are the ``to_dict()`` of the results (what ``--json`` prints).  No HTTP
here: the routes parse requests into :class:`WorkbenchOptions` and call these functions.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
from dataclasses import dataclass

from service.errors import InputError
from service.pointing.bounds import DEFAULT_MAX_RESIDUAL_ARCSEC
from service.pointing.jsonsafe import json_safe
from service.pointing.observations import Observations, read_observations

COLUMNS = ("l_deg", "b_deg", "dl_arcsec", "db_arcsec", "name", "time_utc", "weight", "mask")


@dataclass(frozen=True)
class WorkbenchOptions:
    mount: str | None = None
    latitude_deg: float | None = None
    preset: str | None = None
    terms: str | list[str] | None = None
    weighting: str = "sky"
    auto_mask: bool = False
    mask: tuple[int, ...] = ()
    unmask: tuple[int, ...] | str | None = None
    alpha: float = 0.01
    max_order: int = 3
    name: str = ""
    max_residual_arcsec: float = DEFAULT_MAX_RESIDUAL_ARCSEC
    format: str | None = None
    azimuth_origin: str | None = None
    fix: dict | None = None
    mask_above: float | None = None
    svd_truncate: float | None = None


def observations_from_csv(text: str, options: WorkbenchOptions, source: str = "request body") -> Observations:
    """The observations of a text body: a CSV, a TPOINT run or a PMFIT file, told apart by content
    (``options.format`` forces one)."""
    if not text.strip():
        raise InputError("no observations: the body is empty (send the CSV of docs/design.md section 5, a "
                         "TPOINT run or a PMFIT file: docs/formats.md)")
    return read_observations(source, mount=options.mount, latitude_deg=options.latitude_deg, text=text,
                             format=options.format, azimuth_origin=options.azimuth_origin,
                             max_residual_arcsec=options.max_residual_arcsec)


def rows_to_csv(rows: list[dict], mount: str | None = None, latitude_deg: float | None = None) -> str:
    """JSON rows (the CSV's columns as keys) as CSV text, so both go through one reader."""
    if not rows:
        raise InputError("no observations: the list of points is empty")
    present = [c for c in COLUMNS if any(c in r and r[c] is not None for r in rows)]
    for c in COLUMNS[:4]:
        if c not in present:
            raise InputError(f"every observation needs {', '.join(COLUMNS[:4])}; {c!r} is missing")
    unknown = sorted({k for r in rows for k in r} - set(COLUMNS))
    if unknown:
        raise InputError(f"unknown observation field(s) {unknown}; known: {list(COLUMNS)}")
    buf = io.StringIO()
    if mount:
        buf.write(f"# mount: {mount}\n")
    if latitude_deg is not None:
        buf.write(f"# latitude_deg: {latitude_deg!r}\n")
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(present)
    for i, r in enumerate(rows):
        out = []
        for c in present:
            v = r.get(c)
            if c in COLUMNS[:4] and v is None:
                raise InputError(f"observation {i}: {c} is missing")
            out.append("" if v is None else (repr(float(v)) if isinstance(v, (int, float)) and not isinstance(v, bool) else str(v)))
        writer.writerow(out)
    return buf.getvalue()


def observations_to_rows(obs: Observations) -> list[dict]:
    rows = []
    for i in range(len(obs)):
        rows.append({
            "l_deg": float(obs.p_deg[i]), "b_deg": float(obs.s_deg[i]),
            "dl_arcsec": float(obs.dp_arcsec[i]), "db_arcsec": float(obs.ds_arcsec[i]),
            "name": obs.names[i] if obs.names else None,
            "time_utc": obs.times[i] if obs.times else None,
            "weight": float(obs.weights[i]) if obs.weights is not None else 1.0,
            "mask": obs.mask[i] if obs.mask else None,
        })
    return rows


def prepare(obs: Observations, options: WorkbenchOptions) -> tuple[Observations, list[str]]:
    """Masks and term codes, exactly as ``xymount fit`` applies its options."""
    from service.pointing.terms import resolve_codes

    if options.unmask is not None:
        obs = obs.without_mask() if options.unmask == "all" else obs.without_mask(list(options.unmask))
    if options.mask:
        obs = obs.with_mask(list(options.mask), "manual")
    codes = resolve_codes(obs.kind, options.preset, options.terms)
    return obs, codes


def run_fit(obs: Observations, options: WorkbenchOptions):
    from service.pointing.fit import fit, mask_above
    from service.pointing.outliers import robust_auto_mask

    obs, codes = prepare(obs, options)
    extra = {"fixed": options.fix or None, "truncate": options.svd_truncate}
    if options.mask_above is not None:
        if options.auto_mask:
            raise InputError("give mask_above or auto_mask, not both")
        return mask_above(obs, codes, options.mask_above, weighting=options.weighting, name=options.name, **extra)
    if options.auto_mask:
        return robust_auto_mask(obs, codes, weighting=options.weighting, **extra)
    return fit(obs, codes, weighting=options.weighting, name=options.name, **extra)


def run_improve(obs: Observations, options: WorkbenchOptions, *, allow_drop: bool = False):
    """The improve loop from the model options (the same rules as ``xymount improve``)."""
    from service.pointing.analysis import improve

    obs, codes = prepare(obs, options)
    return improve(obs, codes, weighting=options.weighting, alpha=options.alpha,
                   auto_mask_points=options.auto_mask, allow_drop=allow_drop)


def run_suggest(obs: Observations, options: WorkbenchOptions) -> dict:
    from service.pointing.suggest import suggest

    base = run_fit(obs, options)
    _, codes = prepare(obs, options)
    result = suggest(base.observations, codes, weighting=options.weighting, alpha=options.alpha,
                     max_order=options.max_order, base=base)
    return jsonable(result.to_dict())


def run_diagnose(obs: Observations, options: WorkbenchOptions, plots_dir, plots_url: str) -> dict:
    """Fit, diagnose, draw the PNG plot set into ``plots_dir``; the plots' URLs are under ``plots_url``."""
    from pathlib import Path

    from service.plots import write_plots
    from service.pointing.diagnose import diagnose

    result = run_fit(obs, options)
    diag = diagnose(result, alpha=options.alpha)
    try:
        paths = write_plots(diag, plots_dir)
    except OSError as exc:
        raise InputError(f"cannot write the plots into {plots_dir}: {exc.strerror or exc}") from exc
    urls = [f"{plots_url}/{Path(p).name}" for p in paths]
    return jsonable({"fit": result.to_dict(), "diagnosis": diag.to_dict(), "plots": urls})


#: The conversion every result's ``to_dict`` already applies; kept as a name for the routes.
jsonable = json_safe


def encode_json(value) -> bytes:
    """``value`` (already JSON-safe) as the body FastAPI's ``JSONResponse`` would send."""
    return json.dumps(value, ensure_ascii=False, allow_nan=False, indent=None, separators=(",", ":")).encode("utf-8")


# --- the bodies of the analysis routes, made in an analysis worker process ------------------
# (service/api/analysis_workers.py): the result and its JSON both, so the API's event loop only
# sends the bytes.
class CsvText(str):
    """A request body of observations not read yet (CSV, TPOINT or PMFIT text): the analysis
    worker reads it, so a large file is not parsed beside the API's event loop."""


def _observations(obs: Observations | CsvText, options: WorkbenchOptions) -> Observations:
    return observations_from_csv(str(obs), options) if isinstance(obs, CsvText) else obs


def fit_body(obs: Observations | CsvText, options: WorkbenchOptions) -> bytes:
    """``POST /fit``'s answer: the ``fit --json`` object."""
    return encode_json(jsonable(run_fit(_observations(obs, options), options).to_dict()))


def suggest_body(obs: Observations | CsvText, options: WorkbenchOptions) -> bytes:
    """``POST /suggest``'s answer: the ``suggest --json`` object."""
    return encode_json(run_suggest(_observations(obs, options), options))


def diagnose_body(obs: Observations | CsvText, options: WorkbenchOptions, plots_root, plots_url_root: str) -> bytes:
    """``POST /diagnose``'s answer, its plots drawn into a folder of ``plots_root`` named after the
    observations and options (the same request draws into the same folder)."""
    from pathlib import Path

    obs = _observations(obs, options)
    key = hashlib.sha256(json.dumps([obs.data_hash(), repr(options)]).encode()).hexdigest()[:16]
    return encode_json(run_diagnose(obs, options, Path(plots_root) / key, f"{plots_url_root}/{key}"))


#: a model is "worse" than the active one when its PSD on the judging observations is larger by
#: more than this factor (a refit of the same terms on other stars differs by a few percent)
WORSE_PSD_FACTOR = 1.05


def model_psd_on(model, obs: Observations) -> float:
    """TPOINT's PSD of ``obs`` after applying ``model`` as it is (no refit), k = its term count."""
    from service.pointing.fit import statistics

    dp, ds = model.offsets_for(obs)
    used = obs.used
    k = len(model.codes)
    if obs.n_used <= k:
        return float("nan")
    return statistics(obs.dp_arcsec[used] - dp[used], obs.ds_arcsec[used] - ds[used], obs.s_deg[used], k).psd


def activation_check(candidate, active, obs: Observations, what: str, force: bool) -> dict:
    """Compare the candidate with the active model on ``obs``; refuse a worse one unless ``force``.

    Returns the comparison (both PSDs and the observations used); raises
    :class:`~service.errors.WorseModelError` (HTTP 409) when the candidate is worse.
    """
    from service.errors import WorseModelError

    cand_psd = model_psd_on(candidate, obs)
    act_psd = model_psd_on(active, obs)
    check = {"judged_on": what, "n_used": obs.n_used, "candidate_psd_arcsec": cand_psd,
             "active_psd_arcsec": act_psd, "rule": f"refused when the candidate's PSD is above "
             f"{WORSE_PSD_FACTOR:g} x the active model's, unless force", "forced": bool(force)}
    if math.isfinite(cand_psd) and math.isfinite(act_psd) and cand_psd > WORSE_PSD_FACTOR * act_psd and not force:
        raise WorseModelError(
            f"not activated: on {what} ({obs.n_used} points) this model leaves a PSD of {cand_psd:.2f}\" "
            f"against {act_psd:.2f}\" for the active model ({', '.join(active.codes)}); it would make the "
            "pointing worse. Fit with more terms (e.g. the preset basic plus the missing ones), or activate it "
            "anyway with force", cand_psd, act_psd)
    return jsonable(check)

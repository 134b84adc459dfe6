"""The web pages and what only they need from the API.

The pages (``service/web/static``: plain HTML, CSS and JavaScript, with the plotting library
vendored next to its licence) are served at ``/`` (the mount), ``/calibration`` and
``/workbench``, their files under ``/static``.  Every URL inside them is relative, so the same
files work behind a reverse proxy that serves the service under a path prefix; the API base can
also point at another origin (``?api=`` on any page, see docs/web.md), which the
``server.cors_origins`` setting then allows.

Four small routes under ``/api/v1`` serve the pages (they are ordinary API calls, usable by any
client):

    POST /workbench/upload     an observation file (CSV, TPOINT or PMFIT) read by the project's
                               readers, answered as the normalised observation CSV and its summary
    POST /workbench/analyse    one fit with everything a page draws: the fit (``fit --json``), the
                               residuals of every point, optionally the suggestions, the partial
                               residuals of one candidate term, and a verdict
    GET  /stars                the bright-star catalogue, to pick a star to track by its name
    GET  /sky                  what the sky chart draws: site, limits, the horizon limit (with the
                               horizon mask) and the keyhole as az/el outlines, the Sun and its
                               keep-out, at the mount's time

No numerics here that the workbench or the pointing core do not already own: the routes parse,
call :mod:`service.api.workbench` and the pointing functions, and shape the answer.
"""

from __future__ import annotations

import asyncio
import math
from importlib import resources
from pathlib import Path
from typing import Literal

from typing import Annotated

from fastapi import APIRouter, Query, Request
from fastapi.responses import FileResponse, RedirectResponse
from pydantic import ConfigDict, Field, model_validator

from service.api import workbench as wb
from service.api.fields import MAX_POINTS, MAX_TERMS, CsvText, Id, Int, PointIndex, StrictBody, TermCode
from service.api.routes import AUTH, HEAVY, _HEAVY_DOC, json_body
from service.api.schemas import _one_group_of
from service.errors import InputError, NotFoundError, ObservationFileError

#: The largest observation file the upload takes (a run of ten thousand stars is ~600 kB).
UPLOAD_LIMIT_BYTES = 5_000_000

PAGES = {"/": "index.html", "/calibration": "calibration.html", "/workbench": "workbench.html"}


def static_dir() -> Path:
    """The folder of the pages, inside the installed package."""
    return Path(str(resources.files("service") / "web" / "static"))


# --- request bodies ----------------------------------------------------------------------------
_Body = StrictBody


class AnalyseRequest(_Body):
    """Observations (CSV text, a stored set or a calibration run) and the model options."""

    model_config = ConfigDict(json_schema_extra=_one_group_of(("observations",), ("observation_set_id",), ("run_id",)))

    observations: CsvText | None = Field(default=None, description="the observation CSV as text")
    observation_set_id: Id | None = None
    run_id: Id | None = Field(default=None, description="the observations of this calibration run")
    mount: Literal["xy", "xy-ew", "altaz", "equatorial"] | None = None
    latitude_deg: float | None = Field(default=None, ge=-90.0, le=90.0)
    preset: Literal["basic", "xue2011", "none"] | None = Field(
        default="basic", description="the base model; 'none': the terms alone")
    terms: list[TermCode] = Field(default_factory=list, max_length=MAX_TERMS,
                                  description="codes added to the preset; '-CODE' removes one")
    weighting: Literal["sky", "paper"] = "sky"
    mask: list[PointIndex] = Field(default_factory=list, max_length=MAX_POINTS,
                                   description="point indices (from 0) to mask by hand")
    unmask: list[PointIndex] = Field(default_factory=list, max_length=MAX_POINTS,
                                     description="point indices masked in the data to use again")
    alpha: float = Field(default=0.01, gt=0.0, lt=1.0)
    max_order: Int = Field(default=3, ge=1, le=6)
    suggest: bool = Field(default=False, description="also rank the terms the model lacks")
    partial: str | None = Field(default=None, max_length=16,
                                description="a term code: the partial residuals of the model with it added")

    @model_validator(mode="after")
    def _one_source(self) -> "AnalyseRequest":
        given = [x is not None for x in (self.observations, self.observation_set_id, self.run_id)]
        if sum(given) != 1:
            raise ValueError("give exactly one of observations (CSV text), observation_set_id or run_id")
        return self


# --- the work (in a worker thread) ---------------------------------------------------------------
def read_upload(filename: str, text: str, **options):
    """An uploaded run, read by the reader its content asks for (CSV, TPOINT or PMFIT), never by its
    name: a TPOINT run called ``night.txt`` is a TPOINT run."""
    from service.pointing.observations import read_observations

    name = Path(filename or "upload").name
    if not text.strip():
        raise ObservationFileError(name, None, "the file is empty")
    return read_observations(name, text=text, **options)


def upload_summary(filename: str, text: str, **options) -> dict:
    """The upload read (``options``: ``mount``, ``azimuth_origin``, ``format`` for files that do not
    say them) and its summary."""
    from service.pointing.observations import write_csv

    obs = read_upload(filename, text, **options)
    return {"source": Path(filename or "upload").name, "format": obs.meta.get("format", "csv"), "n": len(obs),
            "n_used": obs.n_used, "mount": obs.kind, "latitude_deg": obs.geometry.latitude_deg,
            "csv": write_csv(obs)}


def _source_text(body: AnalyseRequest, store) -> tuple[str, str]:
    """(CSV text, where it came from)."""
    if body.observations is not None:
        return body.observations, "the uploaded observations"
    if body.observation_set_id is not None:
        head, rows = store.get_observation_set(body.observation_set_id)
        return wb.rows_to_csv(rows, head["mount"], head["latitude_deg"]), f"observation set {body.observation_set_id}"
    run = store.get_calibration_run(body.run_id)
    set_id = run["progress"].get("observation_set_id")
    if set_id is None:
        raise InputError(f"calibration run {body.run_id} has no observations yet")
    head, rows = store.get_observation_set(set_id)
    if not rows:
        raise InputError(f"calibration run {body.run_id} has no observations yet")
    return wb.rows_to_csv(rows, head["mount"], head["latitude_deg"]), f"calibration run {body.run_id}"


def analyse(body: AnalyseRequest, store) -> dict:
    """The workbench page's analysis of ``body``'s observations (posted, or a stored set)."""
    text, source = _source_text(body, store)
    return analyse_text(body, text, source)


def analyse_body(body: AnalyseRequest, text: str, source: str) -> bytes:
    """:func:`analyse` of observations already read, as the JSON body (made in an analysis worker)."""
    return wb.encode_json(analyse_text(body, text, source))


def analyse_text(body: AnalyseRequest, text: str, source: str) -> dict:
    from service.pointing.diagnose import diagnose

    options = wb.WorkbenchOptions(mount=body.mount, latitude_deg=body.latitude_deg, preset=body.preset,
                                  terms=list(body.terms), weighting=body.weighting, mask=tuple(body.mask),
                                  unmask=tuple(body.unmask) if body.unmask else None, alpha=body.alpha,
                                  max_order=body.max_order)
    obs = wb.observations_from_csv(text, options, source)
    for i in (*body.mask, *body.unmask):
        if not 0 <= i < len(obs):
            raise InputError(f"there is no point {i}: the observations have {len(obs)} points, numbered from 0")
    result = wb.run_fit(obs, options)
    diag = diagnose(result, alpha=body.alpha)
    d = diag.to_dict()
    out = {
        "source": source,
        "csv": text if body.observations is None else None,
        "fit": result.to_dict(),
        "axis_names": d["axis_names"],
        "component_labels": d["component_labels"],
        "points": d["points"],
        "diagnosis": {k: d[k] for k in ("findings", "significant", "outliers", "summary", "threshold")},
        "suggest": None,
        "partial": None,
    }
    if body.suggest:
        out["suggest"] = wb.run_suggest(obs, options)
    if body.partial:
        out["partial"] = partial_residuals(obs, options, result, body.partial)
    out["verdict"] = verdict(out)
    return wb.jsonable(out)


def partial_residuals(obs, options: "wb.WorkbenchOptions", base, code: str) -> dict:
    """The residuals of the model with ``code`` added, plus that term's own contribution.

    Plotted against a coordinate they show the effect the term models, and how well its shape
    (the ``term_*`` values) follows the points: TPOINT's way of judging a candidate by eye.
    """
    from service.pointing.model import design_columns
    from service.pointing.terms import get_term

    term = get_term(obs.kind, code.strip())
    if term.code in base.codes:
        raise InputError(f"{term.code} is already in the model")
    terms = [*(options.terms if isinstance(options.terms, list) else []), term.code]
    with_term = wb.run_fit(obs, wb.WorkbenchOptions(**{**options.__dict__, "terms": terms}))
    j = with_term.codes.index(term.code)
    value = float(with_term.values_[j])
    dp_cols, ds_cols = design_columns(obs.geometry, [term], obs.p_deg, obs.s_deg)
    cs = [math.cos(math.radians(s)) for s in obs.s_deg]
    term_dp = dp_cols[:, 0] * value
    term_ds = ds_cols[:, 0] * value
    sky_dp = with_term.residual_dp_ * cs + term_dp * cs
    return {
        "code": term.code, "explanation": term.explanation,
        "value_arcsec": value, "sigma_arcsec": float(with_term.sigmas_[j]),
        "psd_arcsec": with_term.stats.psd, "psd_before_arcsec": base.stats.psd,
        "partial_dp_cos_s_arcsec": sky_dp, "partial_ds_arcsec": with_term.residual_ds_ + term_ds,
        "term_dp_cos_s_arcsec": term_dp * cs, "term_ds_arcsec": term_ds,
    }


def verdict(out: dict) -> dict:
    """The verdict the workbench's results carry, or one from the residual structure tests.

    When the suggestions carry a verdict of their own (or the fit does), that one is shown.
    Otherwise: ``noise`` when no residual plot shows structure at the tests' significance level,
    no point is an unmasked outlier and no candidate term is significant; ``unexplained`` when
    structure remains; ``missing term`` when a catalogue term explains it.
    """
    for holder in (out.get("suggest") or {}, (out.get("suggest") or {}).get("final") or {}, out["fit"],
                   out["fit"].get("final") or {}):
        v = holder.get("verdict") if isinstance(holder, dict) else None
        if v:
            return v if isinstance(v, dict) else {"verdict": str(v), "source": "workbench"}
    diag = out["diagnosis"]
    structure = list(diag["significant"])
    outliers = [o for o in diag["outliers"] if not o.get("masked")]
    candidates = [c for c in ((out.get("suggest") or {}).get("candidates") or []) if c.get("significant")]
    if candidates:
        best = candidates[0]
        return {"verdict": "missing term", "source": "suggest",
                "message": f"{best['code']} is significant (p = {best['p_value']:.2g}): add it and look again"}
    if structure or outliers:
        parts = []
        if structure:
            parts.append("structure remains in " + ", ".join(structure))
        if outliers:
            parts.append(f"{len(outliers)} unmasked outlier(s)")
        tail = "" if out.get("suggest") else "; ask for suggestions"
        return {"verdict": "unexplained", "source": "diagnose", "message": "; ".join(parts) + tail}
    checked = " and no catalogue term is significant" if out.get("suggest") else ""
    return {"verdict": "noise", "source": "diagnose",
            "message": "no residual plot shows structure at the tests' level" + checked}


def sky(config, utc_unix_s: float) -> dict:
    """Site, limits and the forbidden regions of the sky as az/el outlines (degrees), and the Sun."""
    import numpy as np

    from service.control.limits import Limits
    from service.pointing.geometry import MountGeometry

    limits = config.limits
    kind = config.mount
    regions = []
    if kind in ("xy", "xy-ew") and limits.keyhole_deg > 0:
        b_max = 90.0 - limits.keyhole_deg
        geometry = MountGeometry(kind)
        l_deg = np.linspace(-90.0, 90.0, 91)
        for sign, side in ((1.0, "north"), (-1.0, "south")) if kind == "xy" else ((1.0, "east"), (-1.0, "west")):
            az, el = geometry.to_azel(l_deg, np.full_like(l_deg, sign * b_max))
            regions.append({"kind": "keyhole", "side": side, "az_deg": np.asarray(az).tolist(),
                            "el_deg": np.asarray(el).tolist(),
                            "label": f"keyhole ({side}): |B| > {b_max:g} deg"})
    zenith_blind = getattr(limits, "zenith_blind_deg", 0.0) or 0.0
    if kind == "altaz" and zenith_blind > 0:
        az = np.linspace(0.0, 360.0, 73)
        regions.append({"kind": "zenith", "side": "zenith", "az_deg": az.tolist(),
                        "el_deg": [90.0 - zenith_blind] * len(az), "label": f"zenith blind spot ({zenith_blind:g} deg)"})
    az = np.linspace(0.0, 360.0, 361)
    rule = Limits(config.axes, limits)
    horizon = [rule.min_elevation_deg(float(a)) for a in az]
    out = {
        "mount": kind,
        "site": config.site.model_dump(),
        "limits": limits.model_dump(),
        "horizon": {"az_deg": az.tolist(), "el_deg": horizon, "masked": bool(getattr(limits, "horizon_mask", None))},
        "keyholes": [r for r in regions if r["kind"] == "keyhole"],
        "regions": regions,
        "utc_unix_s": utc_unix_s,
        "sun": None,
    }
    try:
        from service.control.ephemeris import sun

        sun_az, sun_el = sun(config.site).horizon(utc_unix_s)
        out["sun"] = {"az_deg": sun_az, "el_deg": sun_el,
                      "keepout_deg": None if getattr(limits, "solar_filter", False)
                      else getattr(limits, "sun_avoidance_deg", None)}
    except ImportError:  # a service without the ephemeris: no Sun on the chart
        pass
    return out


def status_utc(status: dict) -> float:
    """The instant of a status snapshot (the mount's own clock), else now."""
    import time
    from datetime import datetime

    text = (status.get("time") or {}).get("utc") if isinstance(status, dict) else None
    if text:
        try:
            return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()
        except ValueError:
            pass
    return time.time()


# --- routes --------------------------------------------------------------------------------------
def _store(request: Request):
    return request.app.state.store


def build_web_router() -> APIRouter:
    """The routes under ``/api/v1`` that the pages use."""
    router = APIRouter(tags=["web"])

    @router.post("/workbench/upload", dependencies=AUTH,
                 summary="Read an observation file (CSV or TPOINT/PMFIT .dat; ?filename= names it): the "
                         "normalised CSV and its summary",
                 openapi_extra={"requestBody": {"required": True, "content": {
                     "text/plain": {"schema": {"type": "string"}},
                     "application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}}})
    async def upload(request: Request, filename: Annotated[str, Query(max_length=255)] = "",
                     mount: Literal["xy", "xy-ew", "altaz", "equatorial"] | None = None,
                     azimuth_origin: Literal["north", "south"] | None = None,
                     format: Literal["csv", "tpoint", "pmfit"] | None = None) -> dict:
        if len(filename) > 255:
            raise InputError("the file name is longer than 255 characters")
        body = bytearray()
        async for chunk in request.stream():
            body.extend(chunk)
            if len(body) > UPLOAD_LIMIT_BYTES:
                raise InputError(f"the file is larger than {UPLOAD_LIMIT_BYTES // 1_000_000} MB")
        try:
            text = body.decode("utf-8-sig")
        except UnicodeDecodeError:
            raise InputError("the file is not UTF-8 text (send the observation CSV or a TPOINT .dat file)") from None
        return await asyncio.to_thread(upload_summary, filename, text, mount=mount, azimuth_origin=azimuth_origin,
                                       format=format)

    @router.post("/workbench/analyse", dependencies=AUTH + HEAVY, openapi_extra=_HEAVY_DOC,
                 summary="Fit, residuals per point, and optionally suggestions and a candidate's partial residuals")
    async def analyse_route(body: AnalyseRequest, request: Request) -> dict:
        text, source = await asyncio.to_thread(_source_text, body, _store(request))
        return json_body(await request.app.state.analysis.run(analyse_body, body, text, source))

    @router.get("/stars", summary="The bright-star catalogue (the calibration runs' stars): names, J2000 places, "
                                  "proper motions, magnitudes")
    async def stars() -> list[dict]:
        from service.calibration.catalog import bright_stars

        return [star.to_dict() for star in bright_stars()]

    @router.get("/sky", summary="Site, limits, the horizon limit and keyhole outlines, and the Sun, for a sky chart")
    async def sky_route(request: Request) -> dict:
        from service.api.events import read_status

        controller = getattr(request.app.state, "controller", None)
        utc = status_utc(await read_status(controller)) if controller is not None else status_utc({})
        return await asyncio.to_thread(sky, request.app.state.config, utc)

    return router


def build_page_router() -> APIRouter:
    """The pages and their files (not under ``/api/v1``; hidden from the API's schema)."""
    router = APIRouter(include_in_schema=False)
    root = static_dir()

    def page(name: str):
        async def serve_page() -> FileResponse:
            if not (root / name).is_file():
                raise NotFoundError(f"the page {name} is not installed")
            return FileResponse(root / name, media_type="text/html", headers={"Cache-Control": "no-cache"})
        return serve_page

    for path, name in PAGES.items():
        router.add_api_route(path, page(name), methods=["GET"])
        if path != "/":
            # "/workbench/" would make the pages' relative URLs resolve one level too deep.
            router.add_api_route(path + "/", _redirect_to(path.lstrip("/")), methods=["GET"])

    @router.get("/static/{filename:path}")
    async def static(filename: str) -> FileResponse:
        path = (root / filename).resolve()
        if root.resolve() not in path.parents or not path.is_file():
            raise NotFoundError(f"there is no file {filename!r} of the web pages")
        return FileResponse(path, headers={"Cache-Control": "no-cache"})

    return router


def _redirect_to(relative: str):
    async def redirect() -> RedirectResponse:
        return RedirectResponse(f"../{relative}", status_code=308)
    return redirect


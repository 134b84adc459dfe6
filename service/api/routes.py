"""The routes of ``/api/v1``: control, models, the pointing workbench, observations, audit.

Route functions are ``async``; control routes go through the
:class:`~service.control.client.ControllerClient` to the controller process (which applies each
command at its next cycle boundary); database work and fits run in worker threads.
"""

from __future__ import annotations

import asyncio
import json
import re
from pathlib import Path
from urllib.parse import parse_qs

from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Query, Request, Response, Security
from fastapi.responses import FileResponse, JSONResponse, PlainTextResponse
from pydantic import ValidationError

from service.api import workbench as wb
from service.api.fields import IdPath
from service.api.gate import AUTH
from service.api.guard import heavy_analysis
from service.api.schemas import (EnvironmentRequest, FitOptions, GuideRequest, ModelCreate, MoveAxisRequest,
                                 ObservationSetCreate, OffsetRequest, SetParkRequest, SlewRequest, TrackRequest)
from service.errors import InputError, NotFoundError
from service.pointing.bounds import check_term_value

API_PREFIX = "/api/v1"
_PLOT_KEY = re.compile(r"^[0-9a-f]{16}$")
_PLOT_FILE = re.compile(r"^[A-Za-z0-9_.-]+\.png$")

#: ``dependencies=HEAVY`` on a route that runs a fit, a suggestion or a diagnosis (429 when busy).
HEAVY = [Depends(heavy_analysis)]
_HEAVY_DOC = {"x-heavy": True}

#: Twelve stars: enough for the basic preset (ten terms need more than ten points).
_EXAMPLE_CSV = "l_deg,b_deg,dl_arcsec,db_arcsec\n" + "".join(
    f"{l:.1f},{b:.1f},{dl:.1f},{db:.1f}\n" for l, b, dl, db in [
        (-60, -40, 12.1, -3.4), (-45, 10, 8.0, 1.2), (-30, 50, 5.5, 4.1), (-15, -20, 3.2, -2.2),
        (0, 30, 1.0, 2.8), (10, -60, -1.5, -5.0), (20, 0, -2.9, 0.3), (35, 45, -4.4, 3.9),
        (50, -30, -6.1, -1.7), (60, 15, -7.7, 1.1), (70, 60, -9.0, 4.6), (-70, 70, 14.2, 5.3)])

#: The options of a CSV body, as query parameters: the schema the document states and the
#: service enforces (string lengths, patterns, choices here; numbers by FitOptions' bounds).
_QUERY_PARAMETERS = {n: (schema, d) for n, schema, d in [
        ("preset", {"type": "string", "enum": ["basic", "xue2011", "none"]},
         "basic (default), xue2011 or none (CSV body only; JSON bodies carry the options)"),
        ("terms", {"type": "string", "maxLength": 600},
         "comma-separated codes added to the preset; '-CODE' removes"),
        ("weighting", {"type": "string", "enum": ["sky", "paper"]}, "sky (default) or paper"),
        ("auto_mask", {"type": "boolean"}, "mask outliers against a robust (MAD) scale"),
        ("mask", {"type": "string", "pattern": "^[0-9, ]*$", "maxLength": 1500},
         "point indices to mask, e.g. 3,17"),
        ("unmask", {"type": "string", "pattern": "^([0-9, ]*|all)$", "maxLength": 1500},
         "point indices to unmask, or all"),
        ("mount", {"type": "string", "enum": ["xy", "xy-ew", "altaz", "equatorial"]},
         "default: from the file, else xy"),
        ("latitude_deg", {"type": "number", "minimum": -90, "maximum": 90}, "site latitude (equatorial mounts)"),
        ("alpha", {"type": "number", "exclusiveMinimum": 0, "exclusiveMaximum": 1},
         "significance level for suggest and diagnose (default 0.01)"),
        ("max_order", {"type": "integer", "minimum": 1, "maximum": 6},
         "highest harmonic order suggest tries (default 3)"),
        ("max_residual_arcsec", {"type": "number", "exclusiveMinimum": 0, "maximum": 648000},
         "refuse observations with a larger residual on the sky (default 10800)"),
        ("format", {"type": "string", "enum": ["csv", "tpoint", "pmfit"]},
         "csv, tpoint or pmfit (default: told from the body's content)"),
        ("azimuth_origin", {"type": "string", "enum": ["north", "south"]},
         "north or south: where an alt-az TPOINT or PMFIT run counts azimuth from"),
        ("fix", {"type": "string", "maxLength": 600}, "terms held at values, e.g. IA=12.3,CA=0"),
        ("mask_above", {"type": "number", "exclusiveMinimum": 0, "maximum": 648000},
         "fit, mask the points above this on the sky (arcsec), refit"),
        ("svd_truncate", {"type": "number", "exclusiveMinimum": 1, "maximum": 1e16},
         "drop near-singular directions beyond this condition number"),
]}

#: A read that answers JSON, or the CSV file with ?format=csv.
_JSON_OR_CSV = {200: {"description": "JSON, or the observation CSV with ?format=csv",
                      "content": {"application/json": {}, "text/csv": {"schema": {"type": "string"}}}}}

_CSV_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "text/csv": {"schema": {"type": "string"},
                         "example": _EXAMPLE_CSV},
            "application/json": {"schema": {"$ref": "#/components/schemas/FitOptions"}},
        },
    },
    "parameters": [
        {"name": n, "in": "query", "required": False, "schema": schema, "description": d}
        for n, (schema, d) in _QUERY_PARAMETERS.items()
    ],
}


def _controller(request: Request):
    return request.app.state.controller


def _store(request: Request):
    return request.app.state.store


def build_router() -> APIRouter:
    router = APIRouter()

    # --- control ------------------------------------------------------------------------------
    @router.get("/status", tags=["control"], summary="State, encoders, target, model, cycle and link health")
    async def status(request: Request) -> JSONResponse:
        # The latest snapshot, encoded once per snapshot: monitoring polls this many times a second,
        # and it never waits for the controller.
        return Response(_controller(request).status_json(), media_type="application/json")

    @router.post("/slew", tags=["control"], dependencies=AUTH,
                 summary="Slew to fixed axis angles (l_deg, b_deg) or horizon coordinates (az_deg, el_deg)")
    async def slew(body: SlewRequest, request: Request) -> dict:
        ctl = _controller(request)
        if body.l_deg is not None:
            result = await ctl.slew_lb(body.l_deg, body.b_deg)
        else:
            result = await ctl.slew_azel(body.az_deg, body.el_deg)
        await _forget_park(request)
        return result

    @router.post("/track", tags=["control"], dependencies=AUTH,
                 summary="Track a star (ra_deg, dec_deg J2000), a satellite (tle: [line 1, line 2], name) or a body "
                         "(sun, moon, a planet)")
    async def track(body: TrackRequest, request: Request) -> dict:
        ctl = _controller(request)
        if body.tle is not None:
            result = await ctl.track_satellite(body.tle[0], body.tle[1], name=body.name)
        elif body.body is not None:
            result = await ctl.track_body(body.body)
        else:
            result = await ctl.track(
                body.ra_deg, body.dec_deg, name=body.name, pm_ra_mas_yr=body.pm_ra_mas_yr,
                pm_dec_mas_yr=body.pm_dec_mas_yr, parallax_mas=body.parallax_mas, rv_km_s=body.rv_km_s)
        await _forget_park(request)
        return result

    @router.get("/passes", tags=["control"],
                summary="A satellite's passes above the limits: rise, culmination, set, and the peak axis rates of "
                        "this mount and of an alt-az mount")
    async def passes(request: Request,
                     tle: Annotated[list[str], Query(max_length=2, description=(
                         "the two TLE lines: ?tle=LINE1&tle=LINE2, or one tle with the lines separated by "
                         "a newline"))] = [],  # noqa: B006 (FastAPI copies the default)
                     hours: float = 24.0, name: str = "") -> dict:
        tle = list(tle)
        if len(tle) == 1:
            tle = tle[0].replace("\r", "").split("\n")
        tle = [line for line in tle if line.strip()]
        if len(tle) != 2:
            raise InputError("give the two TLE lines: ?tle=LINE1&tle=LINE2 (or one tle with the lines separated "
                             "by a newline)")
        if not (0.0 < hours <= 168.0):
            raise InputError("hours must be more than 0 and at most 168")
        ctl = _controller(request)
        target = ctl.satellite(tle[0], tle[1], name)
        start = ctl._now_utc()
        from service.control import sky

        found = await asyncio.to_thread(sky.find_passes, target, ctl.limits, ctl.frame, start, hours)
        return {"satellite": target.describe(), "mount_kind": ctl.config.mount, "from_utc": sky.iso_utc(start),
                "hours": hours, "horizon_deg": ctl.limits.horizon_deg, "passes": found}

    @router.post("/offset", tags=["control"], dependencies=AUTH,
                 summary="Offset the current target: axes (dl/db), on the sky in RA/Dec or az/el (arcsec), drift rates")
    async def offset(body: OffsetRequest, request: Request) -> dict:
        ctl = _controller(request)
        result = None
        if body.dl_arcsec is not None or body.db_arcsec is not None or not body.sky():
            result = await ctl.set_offset(body.dl_arcsec or 0.0, body.db_arcsec or 0.0)
        if body.sky():
            result = await ctl.set_sky_offset(**body.sky())
        return result

    @router.post("/guide", tags=["control"], dependencies=AUTH,
                 summary="A guide pulse: move north/south/east/west at the guide rate for duration_ms")
    async def guide(body: GuideRequest, request: Request) -> dict:
        return await _controller(request).guide(body.direction, body.duration_ms)

    @router.post("/move-axis", tags=["control"], dependencies=AUTH,
                 summary="Move one axis at a constant rate (0 holds it); the other keeps its motion")
    async def move_axis(body: MoveAxisRequest, request: Request) -> dict:
        result = await _controller(request).move_axis(body.axis, body.rate_deg_s)
        await _forget_park(request)
        return result

    @router.post("/park", tags=["control"], dependencies=AUTH,
                 summary="Slew to the park position and stop: state PARKED, motion refused until /unpark")
    async def park(request: Request) -> dict:
        result = await _controller(request).park()
        await asyncio.to_thread(_store(request).set_meta, "parked", "1")
        return result

    @router.post("/park/position", tags=["control"], dependencies=AUTH,
                 summary="Make where the axes are now the park position (refused while moving; kept across restarts)")
    async def set_park_position(request: Request, body: SetParkRequest | None = None) -> dict:
        result = await _controller(request).set_park_position()
        park = result["park"]
        await asyncio.to_thread(_store(request).set_meta, "park_position", json.dumps([park["l_deg"], park["b_deg"]]))
        return result

    @router.post("/unpark", tags=["control"], dependencies=AUTH, summary="Leave PARKED (to IDLE)")
    async def unpark(request: Request) -> dict:
        result = await _controller(request).unpark()
        await asyncio.to_thread(_store(request).set_meta, "parked", None)
        return result

    @router.put("/environment", tags=["control"], dependencies=AUTH,
                summary="Weather for refraction (pressure_hpa, temperature_c, relative_humidity), from the next cycle")
    async def environment(body: EnvironmentRequest, request: Request) -> dict:
        return await _controller(request).set_environment(**body.model_dump(exclude_none=True))

    @router.post("/stop", tags=["control"], dependencies=AUTH, summary="Brake both axes to rest")
    async def stop(request: Request) -> dict:
        result = await _controller(request).stop()
        await _forget_park(request)
        return result

    @router.post("/reset", tags=["control"], dependencies=AUTH,
                 summary="Leave FAULT (after its cause is cleared): resets the device's latched fault")
    async def reset(request: Request) -> dict:
        return await _controller(request).reset()

    # --- models -------------------------------------------------------------------------------
    @router.get("/models", tags=["models"], summary="All stored model versions")
    async def list_models(request: Request) -> list[dict]:
        return await asyncio.to_thread(_store(request).list_models)

    @router.get("/models/active", tags=["models"], summary="The active model (404 when none is)")
    async def active_model(request: Request) -> dict:
        row = await asyncio.to_thread(_store(request).active_model)
        if row is None:
            raise NotFoundError("no pointing model is active: POST /models/{id}/activate one")
        return _model_record(row, True) | {"activated_utc": row["activated_utc"]}

    @router.get("/models/{model_id}", tags=["models"], summary="One model version, with its fit")
    async def get_model(model_id: IdPath, request: Request) -> dict:
        store = _store(request)
        row = await asyncio.to_thread(store.get_model, model_id)
        active = await asyncio.to_thread(store.active_model_id)
        return _model_record(row, row["id"] == active)

    @router.post("/models", tags=["models"], dependencies=AUTH + HEAVY, status_code=201, openapi_extra=_HEAVY_DOC,
                 summary="Store a new model version, from terms and values or from a fit")
    async def create_model(body: ModelCreate, request: Request) -> dict:
        store = _store(request)
        model, fit_json = await asyncio.to_thread(_build_model, body, store)
        row_id = await asyncio.to_thread(
            store.add_model, model.to_json(), name=body.name, mount=model.kind, content_hash=model.content_hash(),
            source="fit" if body.fit is not None else ("tpoint_mod" if body.tpoint_mod is not None else "terms"),
            fit_json=fit_json, activate=False)
        if body.activate:
            result = await _activate(request, row_id, force=body.force)
            row = await asyncio.to_thread(store.get_model, row_id)
            return _model_record(row, True) | {"activated": result}
        row = await asyncio.to_thread(store.get_model, row_id)
        return _model_record(row, False)

    @router.post("/models/{model_id}/activate", tags=["models"], dependencies=AUTH,
                 summary="Make a model active: stored atomically, in force from the next cycle")
    async def activate_model(model_id: IdPath, request: Request, force: bool = False) -> dict:
        return await _activate(request, model_id, force=force)

    # --- the pointing workbench -----------------------------------------------------------------
    @router.post("/fit", tags=["workbench"], dependencies=AUTH + HEAVY, openapi_extra=_CSV_BODY | _HEAVY_DOC,
                 summary="Fit a model to observations (CSV body or JSON): the 'fit --json' object")
    async def fit(request: Request) -> dict:
        obs, options = await _observations_and_options(request)
        return json_body(await request.app.state.analysis.run(wb.fit_body, obs, options))

    @router.post("/suggest", tags=["workbench"], dependencies=AUTH + HEAVY, openapi_extra=_CSV_BODY | _HEAVY_DOC,
                 summary="Rank the terms the model lacks: the 'suggest --json' object")
    async def suggest(request: Request) -> dict:
        obs, options = await _observations_and_options(request)
        return json_body(await request.app.state.analysis.run(wb.suggest_body, obs, options))

    @router.post("/diagnose", tags=["workbench"], dependencies=AUTH + HEAVY, openapi_extra=_CSV_BODY | _HEAVY_DOC,
                 summary="Where the model fails: residual trends, structure tests, sky regions, outliers, and the URLs "
                         "of the PNG plot set")
    async def diagnose(request: Request) -> dict:
        obs, options = await _observations_and_options(request)
        data_dir = Path(request.app.state.config.data_dir)
        base_url = str(request.base_url).rstrip("/")

        return json_body(await request.app.state.analysis.run(
            wb.diagnose_body, obs, options, data_dir / "plots" / "posted", f"{base_url}{API_PREFIX}/plots"))

    @router.get("/plots/{key}/{filename}", tags=["workbench"], response_class=FileResponse,
                summary="One PNG plot drawn by POST /diagnose")
    async def plot(key: str, filename: str, request: Request):
        if not (_PLOT_KEY.match(key) and _PLOT_FILE.match(filename)):
            raise NotFoundError(f"there is no plot {key}/{filename}")
        path = Path(request.app.state.config.data_dir) / "plots" / "posted" / key / filename
        if not path.is_file():
            raise NotFoundError(f"there is no plot {key}/{filename} (POST /diagnose draws them)")
        return FileResponse(path, media_type="image/png")

    # --- observations -------------------------------------------------------------------------
    @router.get("/observations", tags=["observations"], summary="Stored observation sets")
    async def list_observations(request: Request) -> list[dict]:
        return await asyncio.to_thread(_store(request).list_observation_sets)

    @router.get("/observations/{set_id}", tags=["observations"], responses=_JSON_OR_CSV,
                summary="One observation set: JSON points, or the CSV file with ?format=csv")
    async def get_observations(set_id: IdPath, request: Request, format: Literal["json", "csv"] = "json"):
        head, rows = await asyncio.to_thread(_store(request).get_observation_set, set_id)
        if format == "csv":
            text = wb.rows_to_csv(rows, head["mount"], head["latitude_deg"])
            return PlainTextResponse(text, media_type="text/csv")
        if format != "json":
            raise InputError("format must be json or csv")
        return head | {"points": rows}

    @router.post("/observations", tags=["observations"], dependencies=AUTH, status_code=201,
                 summary="Store an observation set (validated like an observation file)")
    async def add_observations(body: ObservationSetCreate, request: Request) -> dict:
        options = wb.WorkbenchOptions(mount=body.mount, latitude_deg=body.latitude_deg)
        obs = await asyncio.to_thread(_parse_observations, body.observations, options)
        store = _store(request)
        set_id = await asyncio.to_thread(
            store.add_observation_set, wb.observations_to_rows(obs), name=body.name, mount=obs.kind,
            latitude_deg=obs.geometry.latitude_deg, source="api")
        head, rows = await asyncio.to_thread(store.get_observation_set, set_id)
        return head | {"n": len(rows)}

    # --- audit (the calibration runs are in service/api/calibration.py) -------------------------
    @router.get("/audit", tags=["audit"], dependencies=AUTH,
                summary="The latest mutating calls (who, what, when, outcome) and refused calls per client and minute")
    async def audit(request: Request, limit: Annotated[int, Query(ge=1, le=10000)] = 100) -> list[dict]:
        recorder = request.app.state.audit
        if recorder is not None:
            await recorder.flush()  # the counts of refused calls up to this moment
        return await asyncio.to_thread(_store(request).audit_log, limit)

    return router


# --- helpers ------------------------------------------------------------------------------------
async def _forget_park(request: Request) -> None:
    """A park that another command replaced (or a stop cut short) is not a park after a restart."""
    from service.control.states import State

    if _controller(request).sm.state is not State.PARKED:
        store = _store(request)
        if await asyncio.to_thread(store.get_meta, "parked") is not None:
            await asyncio.to_thread(store.set_meta, "parked", None)


def _model_record(row: dict, active: bool) -> dict:
    return {
        "id": row["id"], "name": row["name"], "created_utc": row["created_utc"], "mount": row["mount"],
        "content_hash": row["content_hash"], "source": row["source"], "active": active,
        "model": json.loads(row["model_json"]),
        "fit": json.loads(row["fit_json"]) if row.get("fit_json") else None,
    }


async def _activate(request: Request, model_id: int, *, force: bool = False, judge=None) -> dict:
    """Activate a stored model, unless it fits the judging observations worse than the active one.

    ``judge`` is ``(observations, description)``; by default the latest stored observation set
    of this mount (a calibration run stores its stars as one).  A worse model is refused with
    409 and both PSDs unless ``force`` (workbench.activation_check).
    """
    from service.pointing.model import PointingModel

    store = _store(request)
    config = request.app.state.config
    row = await asyncio.to_thread(store.get_model, model_id)
    model = PointingModel.from_json(row["model_json"], f"model {model_id}")
    for code, value in zip(model.codes, model.values):
        try:
            check_term_value(code, float(value))
        except InputError as exc:
            raise InputError(f"model {model_id} is not activated: {exc}") from None
    if model.kind != config.mount:
        raise InputError(f"model {model_id} is for a {model.kind!r} mount; this mount is {config.mount!r}")
    check = await asyncio.to_thread(_guard, store, model, model_id, force, judge)
    activated_utc = await asyncio.to_thread(store.activate_model, model_id)
    swap = await _controller(request).set_model(model, row["id"], row["name"])
    out = {"id": row["id"], "name": row["name"], "activated_utc": activated_utc, "cycle": swap["cycle"]}
    if check is not None:
        out["comparison"] = check
    return out


def _guard(store, model, model_id: int, force: bool, judge):
    from service.pointing.model import PointingModel

    active_id = store.active_model_id()
    if active_id is None or active_id == model_id:
        return None
    active_row = store.get_model(active_id)
    active = PointingModel.from_json(active_row["model_json"], f"model {active_id}")
    if active.kind != model.kind:
        return None
    if judge is None:
        sets = [s for s in store.list_observation_sets() if s.get("n") and s.get("mount") in (None, model.kind)]
        if not sets:
            return None
        head, rows = store.get_observation_set(sets[-1]["id"])
        obs = wb.observations_from_csv(wb.rows_to_csv(rows, head["mount"], head["latitude_deg"]),
                                       wb.WorkbenchOptions(), f"observation set {head['id']}")
        judge = (obs, f"the latest observation set ({head['id']}, {head.get('name') or 'unnamed'})")
    obs, what = judge
    return wb.activation_check(model, active, obs, what, force)


def _build_model(body: ModelCreate, store):
    from service.pointing.geometry import MountGeometry
    from service.pointing.model import PointingModel

    if body.tpoint_mod is not None:
        from service.pointing.tpoint import read_mod

        mount = body.mount if "mount" in body.model_fields_set else None
        model, _ = read_mod("tpoint_mod", mount=mount, latitude_deg=body.latitude_deg, text=body.tpoint_mod)
        from dataclasses import replace

        return replace(model, name=body.name), None
    if body.terms is not None:
        geometry = MountGeometry(body.mount, body.latitude_deg)
        model = PointingModel(geometry, tuple(t.code for t in body.terms),
                              tuple(t.value_arcsec for t in body.terms),
                              tuple(t.sigma_arcsec for t in body.terms), name=body.name)
        return model, None
    obs, options = _from_fit_options(body.fit, store)
    options = wb.WorkbenchOptions(**{**options.__dict__, "name": body.name})
    result = wb.run_fit(obs, options)
    fit_dict = wb.jsonable(result.to_dict())
    model = result.model
    if model.name != body.name:
        model = PointingModel(model.geometry, model.codes, model.values, model.sigmas, body.name, model.meta)
    return model, json.dumps(fit_dict, allow_nan=False)


def _parse_observations(source, options: wb.WorkbenchOptions):
    if isinstance(source, str):
        return wb.observations_from_csv(source, options)
    import dataclasses

    rows = [r.model_dump(exclude_none=True) for r in source]
    as_csv = dataclasses.replace(options, format="csv", azimuth_origin=None)
    return wb.observations_from_csv(wb.rows_to_csv(rows, options.mount, options.latitude_deg), as_csv,
                                    "posted points")


def _options_from(fo: FitOptions) -> wb.WorkbenchOptions:
    return wb.WorkbenchOptions(
        mount=fo.mount, latitude_deg=fo.latitude_deg, preset=fo.preset, terms=fo.terms, weighting=fo.weighting,
        auto_mask=fo.auto_mask, mask=tuple(fo.mask),
        unmask=fo.unmask if fo.unmask in (None, "all") else tuple(fo.unmask),
        alpha=fo.alpha, max_order=fo.max_order, max_residual_arcsec=fo.max_residual_arcsec, format=fo.format,
        azimuth_origin=fo.azimuth_origin, fix=dict(fo.fix) if fo.fix else None, mask_above=fo.mask_above,
        svd_truncate=fo.svd_truncate)


def _from_fit_options(fo: FitOptions, store):
    options = _options_from(fo)
    if fo.observation_set_id is not None:
        head, rows = store.get_observation_set(fo.observation_set_id)
        text = wb.rows_to_csv(rows, options.mount or head["mount"],
                              options.latitude_deg if options.latitude_deg is not None else head["latitude_deg"])
        import dataclasses

        as_csv = dataclasses.replace(options, format="csv", azimuth_origin=None)
        return wb.observations_from_csv(text, as_csv, f"observation set {fo.observation_set_id}"), options
    return _parse_observations(fo.observations, options), options


def json_body(body: bytes) -> Response:
    """An answer whose JSON an analysis worker has already made."""
    return Response(content=body, media_type="application/json")


async def _observations_and_options(request: Request):
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    body = await request.body()
    if content_type in ("text/csv", "text/plain", "application/csv"):
        try:
            text = body.decode("utf-8")
        except UnicodeDecodeError:
            raise InputError("the text body is not UTF-8 text") from None
        query = {k: v[-1] for k, v in parse_qs(request.url.query).items()}
        options = _query_options(query)
        return wb.CsvText(text), options  # read in the analysis worker, with the rest of the work
    if content_type not in ("application/json", ""):
        raise InputError(f"send the observations as text/csv or application/json, not {content_type!r}")
    if not body.strip():
        raise InputError("no body: send the observations as text/csv, or a JSON object of fit options")
    try:
        data = json.loads(body)  # RequestLimits has checked its size, encoding and depth
    except json.JSONDecodeError as exc:
        raise InputError(f"the body is not valid JSON ({exc.msg} at line {exc.lineno})") from None
    except ValueError as exc:  # e.g. an integer of more than 4300 digits
        raise InputError(f"the body cannot be read as JSON: {str(exc)[:200]}") from None
    try:
        fo = FitOptions.model_validate(data)
    except ValidationError as exc:
        from service.api.app import describe_request_errors

        raise InputError(describe_request_errors(exc.errors())) from None
    return await asyncio.to_thread(_from_fit_options, fo, _store(request))


_QUERY_KEYS = set(_QUERY_PARAMETERS)


def _check_query_text(key: str, value: str) -> None:
    schema = _QUERY_PARAMETERS[key][0]
    if schema["type"] != "string":
        return
    if len(value) > schema.get("maxLength", 10**9):
        raise InputError(f"{key}: longer than {schema['maxLength']} characters")
    if "enum" in schema and value not in schema["enum"]:
        raise InputError(f"{key}: must be one of {', '.join(schema['enum'])}")
    if "pattern" in schema and not re.search(schema["pattern"], value):
        raise InputError(f"{key}: {value[:40]!r} is not a list of point indices")


def _fix_query(value: str) -> dict[str, str]:
    fixed = {}
    for part in value.split(","):
        code, sep, number = part.partition("=")
        if not part.strip():
            continue
        if not sep:
            raise InputError(f"fix takes CODE=VALUE pairs separated by commas, got {part!r}")
        fixed[code.strip().upper()] = number.strip()
    return fixed


def _query_options(query: dict) -> wb.WorkbenchOptions:
    unknown = sorted(set(query) - _QUERY_KEYS)
    if unknown:
        raise InputError(f"unknown query parameter(s) {unknown[:10]}; known: {sorted(_QUERY_KEYS)}")
    for key, value in query.items():
        _check_query_text(key, value)
    data: dict = {"observations": "x"}
    for key, value in query.items():
        if key in ("mask", "unmask"):
            if key == "unmask" and value.strip().lower() == "all":
                data[key] = "all"
            else:
                data[key] = [p for p in value.split(",") if p.strip()]
        elif key == "terms":
            data[key] = value
        elif key == "fix":
            data[key] = _fix_query(value)
        else:
            data[key] = value
    try:
        fo = FitOptions.model_validate(data, strict=False)  # query values are text: "0.05", "true"
    except ValidationError as exc:
        from service.api.app import describe_request_errors

        raise InputError(describe_request_errors(exc.errors())) from None
    return _options_from(fo)

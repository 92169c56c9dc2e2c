"""The stages of ``innovcnn run``: generate -> train PVNet -> train the Innovation CNN -> evaluate -> report.

Each stage resumes: generation with ``--resume``; a model whose run holds ``done.json`` is not trained
again, an interrupted one continues from its checkpoint; evaluation is rerun (it is cheap next to training).
Run layout: ``RUNS/pvnet/obj_XXXXXX/``, ``RUNS/innov/obj_XXXXXX/``, ``RUNS/report/``, where RUNS defaults to
``<dataset output>_runs``. The ``pvnet``, ``innov`` and ``evaluate`` sections are parsed and checked once per
command (:func:`innovcnn.config.load_sections`); a stage takes them typed (``sections``), or parses them itself
when called alone.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import time
from pathlib import Path

import yaml

from datagen.bop.files import atomic_write_text
from datagen.config.pipeline import PipelineConfig, to_dict

from .config import Sections, load_sections
from .errors import EvaluationError, TrainError
from .nets.checkpoints import config_differences, data_matches, file_digest, run_dir, run_lock
from .train.loop import train

log = logging.getLogger(__name__)

__all__ = ["runs_root", "train_stage", "evaluate_stage", "run_pipeline", "object_ids"]


def runs_root(cfg: PipelineConfig, out: str | Path | None = None) -> Path:
    return Path(out) if out else Path(str(cfg.output).rstrip("/") + "_runs")


def object_ids(cfg: PipelineConfig, chosen: list | None, error: type = TrainError) -> list[int]:
    """The object ids ``chosen`` (every object of the pipeline where empty); ``error`` (the stage's error
    class) names those the pipeline does not have."""
    ids = [o.id for o in cfg.objects]
    if chosen:
        bad = [i for i in chosen if i not in ids]
        if bad:
            raise error(f"objects {bad} are not in the pipeline (objects: {ids})")
        return list(chosen)
    return ids


def train_stage(cfg: PipelineConfig, kind: str, data: Path, runs: Path, resume: bool = True,
                device: str | None = None, where: str = "<pipeline>", progress: bool = True, tc=None,
                pvnet_runs: Path | None = None, restart: bool = False, sections: Sections | None = None) -> dict:
    """Train ``kind`` for every configured object; finished runs (done.json) trained with the same settings
    and data are skipped, others are refused (:func:`check_run_matches`) unless ``restart`` clears them
    first. ``tc`` overrides the section's settings (of ``sections``, parsed from ``cfg`` when None);
    ``pvnet_runs`` is where the frozen PVNets are (default ``runs``)."""
    if tc is None:
        sections = sections or load_sections(cfg, where)
        tc = sections.pvnet if kind == "pvnet" else sections.innov
    pvnet_runs = pvnet_runs or runs
    out = {}
    rank0 = int(os.environ.get("RANK", "0")) == 0
    for oid in object_ids(cfg, tc.objects):
        rdir = run_dir(runs, kind, oid)
        with run_lock(rdir) if rank0 else contextlib.nullcontext():   # from the done check to done.json
            out[oid] = _train_object(cfg, kind, oid, data, runs, pvnet_runs, tc, resume, restart, device,
                                     progress)
        _ddp_barrier()                    # and no rank goes on (to a stage that reads done.json) before it exists
    return out


def _train_object(cfg: PipelineConfig, kind: str, oid: int, data: Path, runs: Path, pvnet_runs: Path, tc,
                  resume: bool, restart: bool, device, progress: bool) -> dict:
    """One object of :func:`train_stage`: skip a finished run that matches, else train and write done.json."""
    rdir = run_dir(runs, kind, oid)
    done = rdir / "done.json"
    pvnet_ckpt = run_dir(pvnet_runs, "pvnet", oid) / "checkpoint.pt" if kind == "innov" else None
    if restart:
        clear_run(rdir)
    if done.is_file():
        check_run_matches(rdir, tc, data, pvnet_ckpt if tc_uses_pvnet(kind, tc) else None)
        log.info("%s object %d: already trained with these settings (%s)", kind, oid, done)
        return read_run_json(done)
    if tc_uses_pvnet(kind, tc) and not (run_dir(pvnet_runs, "pvnet", oid) / "done.json").is_file():
        raise TrainError(f"{run_dir(pvnet_runs, 'pvnet', oid)}: PVNet for object {oid} is not trained yet "
                         f"(run `innovcnn train ... --model pvnet` first)")
    summary = train(kind, data, runs, oid, tc, pipeline_dict=to_dict(cfg),
                    fps=(cfg.keypoints.num_fps, cfg.keypoints.include_center),
                    resume=resume and (rdir / "checkpoint.pt").exists(), device=device,
                    pvnet_ckpt=pvnet_ckpt, progress=progress)
    if summary.get("rank", 0) == 0:       # after train()'s closing barrier: no rank can still fail
        atomic_write_text(done, json.dumps(summary, indent=1))
    return summary


def tc_uses_pvnet(kind: str, tc) -> bool:
    """Whether a model of ``kind`` trained with ``tc`` starts from a frozen PVNet (its run depends on one)."""
    return kind == "innov" and tc.init == "pvnet"


def read_run_json(path: Path) -> dict:
    """A run's JSON file (done.json); an unreadable or truncated one is one line naming it and the way out."""
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise TrainError(f"{path}: unreadable ({type(exc).__name__}); pass --restart to train again") from None
    if not isinstance(rec, dict):
        raise TrainError(f"{path}: not a run record (a JSON object); pass --restart to train again")
    return rec


RUN_FILES = ("checkpoint.pt", "checkpoint.pt.tmp", "metrics.jsonl", "metrics.jsonl.tmp", "config.yaml",
             "done.json", "done.json.tmp", "keypoints.json")


def clear_run(rdir: Path) -> None:
    """Delete what a training run wrote in ``rdir`` (and nothing else)."""
    for name in RUN_FILES:
        (rdir / name).unlink(missing_ok=True)


def check_run_matches(rdir: Path, tc, data: Path, pvnet_ckpt: Path | None = None) -> None:
    """Refuse a finished run whose settings or data differ from ``tc`` and ``data`` (the keys that change the
    model: everything but :data:`innovcnn.nets.checkpoints.RUN_NEUTRAL_KEYS`), or, with ``pvnet_ckpt``, that was trained
    on another PVNet than that checkpoint holds now (an Innovation run), naming the keys and the way out."""
    cfg_file = rdir / "config.yaml"
    try:
        rec = yaml.safe_load(cfg_file.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise TrainError(f"{cfg_file}: unreadable ({type(exc).__name__}); pass --restart to train again") from None
    if not isinstance(rec, dict) or not isinstance(rec.get("train"), dict):
        raise TrainError(f"{cfg_file}: not a run's settings (no 'train' mapping); pass --restart to train again")
    diff = config_differences(rec["train"], to_dict(tc))
    if not data_matches(rec.get("data_digest"), data):
        diff.append("the data (dataset.yaml changed)")
    sources = rec.get("sources")
    for i, src in enumerate((sources.get("sources") if isinstance(sources, dict) else None) or []):
        if isinstance(src, dict) and "data_digest" in src and not data_matches(src["data_digest"], src.get("root", "")):
            diff.append(f"the data of train_sources[{i}] ({src.get('root')}/dataset.yaml changed)")
    if pvnet_ckpt is not None:
        now = file_digest(pvnet_ckpt) if Path(pvnet_ckpt).is_file() else None
        if rec.get("pvnet_sha1") is None or rec.get("pvnet_sha1") != now:
            diff.append(f"the PVNet it starts from ({pvnet_ckpt} is another checkpoint now)")
    if diff:
        raise TrainError(f"{rdir}: trained with other settings ({', '.join(diff)}); pass --restart to train "
                         f"again, or --out for another runs folder")


def evaluate_stage(cfg: PipelineConfig, data: Path, runs: Path, report_dir: Path | None = None,
                   pvnet: str | None = None, innov: str | None = None, device: str | None = None,
                   where: str = "<pipeline>", with_innov: bool = True, progress: bool = True,
                   extra_settings: dict | None = None, bop_results: str | Path | None = None,
                   bop_dataset: str | None = None, sections: Sections | None = None) -> dict:
    """Evaluate every configured object and write the report, with the ``evaluate`` section of ``sections``
    (parsed from ``cfg`` when None). ``pvnet``/``innov`` override the checkpoint (a file, for one object, or a
    runs folder). ``bop_results``: a folder for the BOP19 CSVs of PVNet (``pvnet_DATASET-SPLIT.csv``) and
    PVNet + Innovation (``pvnet-innov_...``); DATASET defaults to the data folder's name."""
    from .config import min_visib
    from .eval.evaluate import evaluate_object
    from .eval.report import write_report
    pv, inn, ev = sections or load_sections(cfg, where)
    train_data = data
    if ev.data is not None:                    # a real test set, not the generated one
        data = Path(ev.data["root"])
        if not data.is_dir():
            raise EvaluationError(f"{where}: evaluate.data.root {data}: dataset folder not found")
    report_dir = Path(report_dir) if report_dir else runs / "report"
    for folder, what in ((report_dir, "the report folder"), (bop_results, "--bop-results")):
        _output_folder(folder, what)           # before the work, not after it
    results, made_from = [], {}
    ids = object_ids(cfg, ev.objects, EvaluationError)

    def ckpt(override, kind, oid):
        if override is None:
            return run_dir(runs, kind, oid) / "checkpoint.pt"
        p = Path(override)
        if p.is_dir():
            return run_dir(p, kind, oid) / "checkpoint.pt"
        if len(ids) > 1:
            raise EvaluationError(f"--{kind} {p}: a single checkpoint file needs one object (set evaluate.objects)")
        return p

    t0 = time.perf_counter()
    for oid in ids:
        pp = ckpt(pvnet, "pvnet", oid)
        if not pp.is_file():
            raise EvaluationError(f"{pp}: checkpoint not found (train PVNet first: innovcnn train ... --model pvnet)")
        ip = ckpt(innov, "innov", oid) if with_innov else None
        if ip is not None and not ip.is_file():
            if innov is not None:
                raise EvaluationError(f"{ip}: Innovation CNN checkpoint not found")
            log.warning("object %d: no Innovation CNN checkpoint (%s); evaluating PVNet alone", oid, ip)
            ip = None
        res = evaluate_object(data, oid, pp, ev, innov_ckpt=ip, device=device,
                              overlay_dir=report_dir / "overlays", progress=progress)
        made_from[str(oid)] = {"pvnet": {"path": str(pp), "sha1": file_digest(pp)},   # what the figures are of
                               **({"innov": {"path": str(ip), "sha1": file_digest(ip)}} if ip is not None else {})}
        results.append(res)
    from .nets.budget import read_unit, with_units
    unit = read_unit(runs)
    for r in results:                          # the training budget beside every figure, in units where known
        r["budget"] = {k: with_units(b, unit) for k, b in (r.get("budget") or {}).items()}
    names = {o.id: o.name or str(o.id) for o in cfg.objects}
    scored = {"root": str(data), "split": ev.split, "generated": ev.data is None,
              "test_targets": ev.test_targets, "min_visib_fract": min_visib(ev),
              "image_lists": {str(k): v for k, v in ev.image_lists.items()},
              "instances": {str(r["obj_id"]): r["images"] for r in results}}
    settings = {"evaluate": to_dict(ev), "pvnet_train": to_dict(pv), "innov_train": to_dict(inn),
                "data": str(data), "train_data": str(train_data), "scored": scored,
                "seconds": round(time.perf_counter() - t0, 1), "budget_unit": unit, "checkpoints": made_from,
                **(extra_settings or {})}
    rep = write_report(results, report_dir, settings, names)
    if bop_results is not None:
        rep["bop_results"] = _write_bop_results(results, Path(bop_results), bop_dataset or Path(data).name,
                                                ev.split)
    return rep


def _write_bop_results(results: list, folder: Path, dataset: str, split: str) -> list[str]:
    """Write the BOP19 CSVs of PVNet and PVNet + Innovation (of the models that were evaluated) into
    ``folder``; returns their paths."""
    from .eval.bop_results import result_name, rows_from_evaluation, write_bop19_csv
    files = []
    for model, method in (("pvnet", "pvnet"), ("innov", "pvnet-innov")):
        if any(r.get(model) for r in results):
            files.append(str(write_bop19_csv(folder / result_name(method, dataset, split),
                                             rows_from_evaluation(results, model))))
    return files


def _output_folder(folder: str | Path | None, what: str) -> None:
    """Create an output folder of evaluation now, or raise one line naming it (a file in its place, no
    permission), so that a bad path fails before the work rather than after it."""
    if folder is None:
        return
    try:
        Path(folder).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise EvaluationError(f"{what} {folder}: cannot be a folder ({exc.strerror or exc})") from None
    if not Path(folder).is_dir():
        raise EvaluationError(f"{what} {folder}: not a folder")


def ablation_stage(cfg: PipelineConfig, data: Path, runs: Path, where: str = "<pipeline>",
                   device: str | None = None, progress: bool = True) -> dict:
    """The ablation table: the Innovation CNN trained once per variant of the ``ablation`` section (each a
    set of overrides of ``innov``, e.g. ``no_autoencoder: {autoencoder: false}``) beside the pipeline's own
    settings, all with the same PVNet and data, scored by the mean ADD(-S) over the evaluated objects (of the
    final model). Writes ``RUNS/report/ablation.{md,json}``."""
    from datagen.config.pipeline import ConfigError, from_dict

    from .config import InnovTrainConfig, check_training
    from .eval.evaluate import evaluate_object
    from .eval.report import ablation_markdown, summarize
    if not cfg.ablation:
        raise ConfigError(f"{where}: no 'ablation' section (variant name -> overrides of 'innov')")
    _, inn, ev = load_sections(cfg, where)
    if "pipeline" in cfg.ablation:
        raise ConfigError(f"{where}: 'ablation.pipeline': the name is the baseline row (the 'innov' section as "
                          f"it is); give the variant another name")
    variants = {"pipeline": {}, **cfg.ablation}
    table = {}
    for name, over in variants.items():         # every variant checked before any is trained
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", str(name)) or ".." in str(name):
            raise ConfigError(f"{where}: 'ablation.{name}': a variant name must be letters, digits, '_', '-' "
                              f"or '.' (it names a folder under the runs folder)")
        if not isinstance(over, dict):
            raise ConfigError(f"{where}: 'ablation.{name}' must be a mapping of innov keys")
    tcs = {"pipeline": inn}
    for name, over in cfg.ablation.items():     # parsed and checked as the innov section is, before any training
        tcs[name] = from_dict(InnovTrainConfig, {**cfg.innov, **over}, where, prefix=f"ablation.{name}.")
        check_training(tcs[name], f"ablation.{name}", cfg.base_dir, where)
    for name, tc in tcs.items():
        vruns = runs if name == "pipeline" else runs / "ablation" / name
        train_stage(cfg, "innov", data, vruns, device=device, where=where, progress=progress, tc=tc,
                    pvnet_runs=runs)
        adds = []
        for oid in object_ids(cfg, ev.objects, EvaluationError):
            res = evaluate_object(data, oid, run_dir(runs, "pvnet", oid) / "checkpoint.pt", ev,
                                  innov_ckpt=run_dir(vruns, "innov", oid) / "checkpoint.pt", device=device,
                                  progress=progress)
            adds.append(summarize(res)["innov"]["add_s"])
        table[name] = {"settings": {k: getattr(tc, k) for k in ("autoencoder", "backprop", "init", "update")},
                       "add_s": sum(adds) / len(adds)}
    out = runs / "report"
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "ablation.json", json.dumps(table, indent=1))
    atomic_write_text(out / "ablation.md", "# Ablation (mean ADD(-S) %, final models)\n\n" + ablation_markdown(table))
    return table


def _ddp_barrier() -> None:
    """Meet the other ranks where a process group runs (torchrun); nothing otherwise."""
    import torch.distributed as dist
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def _ddp_wait_group(device: str):
    """Under torchrun (WORLD_SIZE > 1): start the process group for ``device`` and return (rank, a gloo group
    whose barrier waits up to 48 h, for the other ranks to wait out rank 0's generation); else (0, None)."""
    import os
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return 0, None
    from datetime import timedelta

    import torch.distributed as dist

    from .nets.checkpoints import resolve_device
    from .train.loader import init_distributed
    rank, _, _ = init_distributed(resolve_device(device))
    return rank, dist.new_group(backend="gloo", timeout=timedelta(hours=48))


def run_pipeline(cfg: PipelineConfig, where: str, device: str | None = None, progress: bool = True) -> dict:
    """generate -> train PVNet -> train Innovation -> evaluate, each resuming; on a CPU the budget unit first
    (:func:`innovcnn.nets.budget.recorded_unit`), so that the report gives training budgets in units, and, where
    this run measured it, again after training (:func:`innovcnn.nets.budget.remeasure_unit`: the mean of both)."""
    from datagen.run.generate import generate

    from .nets.budget import read_unit, recorded_unit, remeasure_unit
    from .nets.checkpoints import resolve_device
    sections = load_sections(cfg, where)            # fail on a bad section before hours of generation
    pv = sections.pvnet
    data = Path(cfg.output)
    runs = runs_root(cfg)
    t0 = time.perf_counter()
    timings = {}
    rank, wait = _ddp_wait_group(device or pv.device)
    fresh_unit = rank == 0 and read_unit(runs) is None      # this run measures the unit (not a resumed one)
    unit = recorded_unit(runs, resolve_device(device or pv.device)) if rank == 0 else None
    if rank == 0:                                   # under torchrun only rank 0 generates; the others wait
        gen_summary = generate(cfg, out=data, resume=True, progress=progress)
        timings["generate_s"] = gen_summary["seconds"]
    if wait is not None:
        import torch.distributed as dist
        dist.barrier(group=wait)
    t = time.perf_counter()
    train_stage(cfg, "pvnet", data, runs, device=device, where=where, progress=progress, sections=sections)
    timings["train_pvnet_s"] = round(time.perf_counter() - t, 1)
    t = time.perf_counter()
    train_stage(cfg, "innov", data, runs, device=device, where=where, progress=progress, sections=sections)
    timings["train_innov_s"] = round(time.perf_counter() - t, 1)
    if rank != 0:                                   # evaluation and the report are rank 0's
        return {"report": None, "timings": timings, "summaries": [], "rank": rank}
    if unit and fresh_unit:                         # measured again after training: the mean of both
        unit = remeasure_unit(runs, unit)
    t = time.perf_counter()
    rep = evaluate_stage(cfg, data, runs, device=device, where=where, progress=progress,
                         extra_settings={"timings": timings}, sections=sections)
    timings["evaluate_s"] = round(time.perf_counter() - t, 1)
    timings["total_s"] = round(time.perf_counter() - t0, 1)
    if unit:
        timings["total_units"] = round(1000.0 * timings["total_s"] / unit)
        log.info("pipeline done in %.1f s (%d budget units of %.0f ms): %s", timings["total_s"],
                 timings["total_units"], unit, rep["report"])
    else:
        log.info("pipeline done in %.1f s: %s", timings["total_s"], rep["report"])
    return {"report": rep["report"], "timings": timings, "summaries": rep["summaries"]}

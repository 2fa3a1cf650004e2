"""``sceneopt live FOLDER --out DIR``: fuse a folder's images one view at a time, live.

FOLDER is a plain image folder with ``cameras.json`` (``docs/images.md``) or a BOP scene folder. With
``--replay`` its images are fed in order and the command exits; without, the folder is followed: every
``--poll`` seconds it is listed again (``cameras.json`` re-read) and each new image whose entry exists
is added once, when its file has stopped changing; an image without its entry yet waits. It stops after
``--timeout`` seconds without a new image, or on Ctrl-C (exit 130). ``DIR/scene.rrd`` holds the scene
after every added view (``view`` timeline) and is valid at any moment. After every added view DIR also
holds the scene as ``sceneopt next-view`` reads a run folder (``write_next_view_inputs``), so the next
best view can be asked for between two pictures. ``docs/live.md``.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import typer

from eprogdr.bop.records import ImageRecord
from eprogdr.cli_support import cli_errors, interrupted_exit
from eprogdr.errors import InputError
from eprogdr.output_paths import check_output
from sceneopt.inputs.images import CAMERAS_JSON, SCENE_CAMERA_JSON, ImageSet, load_image_set

RRD_NAME = "scene.rrd"


def _one_plain_image(folder: Path, name: str, doc: dict) -> ImageRecord:
    """One image of a plain folder, read and checked by ``load_image_set`` (every rule of
    ``docs/images.md``): a scratch folder holds links to it (and its depth) and a cameras.json with its
    entry only, because the loader wants an entry for every image on disk and the followed folder has
    images whose entries have not been written yet."""
    entry = doc["images"][name]
    with tempfile.TemporaryDirectory(prefix="sceneopt-live-") as tmp:
        t = Path(tmp)
        (t / name).symlink_to((folder / name).absolute())
        depth = entry.get("depth") if isinstance(entry, dict) else None
        if isinstance(depth, str) and (folder / depth).is_file() and "/" not in depth:
            (t / depth).symlink_to((folder / depth).absolute())
        one = {"images": {name: entry}, **({"K": doc["K"]} if "K" in doc else {})}
        (t / CAMERAS_JSON).write_text(json.dumps(one))
        try:
            rec = load_image_set(t).records[0]
        except InputError as e:
            # Name the followed folder's files, not the scratch copies.
            raise InputError(
                e.detail.replace(str(t), str(folder)), path=folder / CAMERAS_JSON, field=e.field
            ) from None
    return dataclasses.replace(
        rec,
        rgb_path=folder / name,
        depth_path=None if rec.depth_path is None else folder / rec.depth_path.name,
    )


class FolderFollower:
    """New images of a folder, each once: :meth:`poll` -> [(view id, name, record or the InputError)].

    Plain folders: an image is ready when ``cameras.json`` (re-read each poll; a half-written file is
    read again next time) has its entry and its file is at least ``settle`` seconds old (a file being
    copied is not read half-way); ids are given in the order images become ready. BOP scene folders
    are re-read whole (``load_image_set``) and their new im_ids returned.
    """

    def __init__(self, folder: Path, settle: float = 0.5):
        self.folder = Path(folder)
        self.settle = settle
        self.seen: set[str] = set()
        self._next = 0

    def poll(self) -> list[tuple[int, str, ImageRecord | InputError]]:
        if (self.folder / SCENE_CAMERA_JSON).is_file():
            return self._poll_bop()
        path = self.folder / CAMERAS_JSON
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError):
            return []  # not there yet, or being written: read it again next poll
        if not isinstance(doc, dict) or not isinstance(doc.get("images"), dict):
            return []
        from sceneopt.inputs.images import IMAGE_SUFFIXES

        out: list[tuple[int, str, ImageRecord | InputError]] = []
        now = time.time()
        for p in sorted(self.folder.iterdir()):
            name = p.name
            if name in self.seen or not p.is_file() or p.suffix.lower() not in IMAGE_SUFFIXES:
                continue
            if name not in doc["images"] or now - p.stat().st_mtime < self.settle:
                continue
            if _is_depth_of_another(name, doc):
                continue
            self.seen.add(name)
            try:
                rec: ImageRecord | InputError = _one_plain_image(self.folder, name, doc)
            except InputError as e:
                rec = e
            out.append((self._next, name, rec))
            self._next += 1
        return out

    def _poll_bop(self) -> list[tuple[int, str, ImageRecord | InputError]]:
        try:
            images = load_image_set(self.folder, decode=False)
        except InputError:
            return []  # a file mid-write: read again next poll
        out: list[tuple[int, str, ImageRecord | InputError]] = []
        for im_id in images.im_ids:
            name = images.names[im_id]
            if name not in self.seen:
                self.seen.add(name)
                out.append((im_id, name, images.records[im_id]))
        return out


def _is_depth_of_another(name: str, doc: dict) -> bool:
    return any(isinstance(e, dict) and e.get("depth") == name for e in doc["images"].values())


def _replay(images: ImageSet) -> Iterator[tuple[int, str, ImageRecord | InputError]]:
    for im_id in images.im_ids:
        yield im_id, images.names[im_id], images.records[im_id]


def _print_objects(scene) -> None:
    est = scene.estimate
    typer.echo(f"{len(est.objects)} objects, {len(scene.views)} views fused")
    typer.echo(f"{'object':>6} {'obj_id':>6} {'views':>5} {'x':>8} {'y':>8} {'z':>8}  3σ (m)")
    for o in est.objects:
        t = o.T_world_obj[:3, 3]
        sig = (
            "-" if o.covariance is None else f"{3 * float(o.covariance[3:, 3:].diagonal().max()) ** 0.5:.3f}"
        )
        typer.echo(
            f"{o.object_index:>6} {o.obj_id:>6} {len(o.support):>5} "
            f"{t[0]:>8.3f} {t[1]:>8.3f} {t[2]:>8.3f}  {sig}"
        )
    for n in est.notes:
        typer.echo(f"note: {n}")


def live_command(
    folder: Path = typer.Argument(..., help="A plain image folder with cameras.json, or a BOP scene folder."),
    out: Path = typer.Option(..., "--out", help="Output folder (scene.rrd)."),
    models: str | None = typer.Option(
        None, "--models", help="BOP models folder, a mesh file or 'demo' (default: the BOP dataset's)."
    ),
    estimator: str = typer.Option("demo", "--estimator", help="Estimator checkpoint, or 'demo'."),
    detector: str | None = typer.Option(None, "--detector", help="Detector checkpoint, or 'demo'."),
    gt_boxes: bool = typer.Option(False, "--gt-boxes", help="Ground-truth boxes (BOP folders).", metavar=""),
    cameras: str = typer.Option("auto", "--cameras", help="known | unknown | auto (known when poses given)."),
    method: str = typer.Option("max-sum", "--method", help="max-sum | max | robust-gaussian."),
    replay: bool = typer.Option(
        False, "--replay", help="Feed the folder's images in order, then exit.", metavar=""
    ),
    connect: bool = typer.Option(
        False, "--connect", help="Also stream to a running rerun viewer.", metavar=""
    ),
    spawn: bool = typer.Option(False, "--spawn", help="Spawn a rerun viewer and stream to it.", metavar=""),
    poll: float = typer.Option(1.0, "--poll", help="Seconds between looks at the folder."),
    timeout: float = typer.Option(
        60.0, "--timeout", help="Stop after this many seconds without a new image."
    ),
    samples: int | None = typer.Option(None, "--samples", help="Pose samples per detection."),
    device: str | None = typer.Option(None, "--device", help="torch device (default: CUDA when available)."),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="Replace the outputs of an earlier run in --out.", metavar=""
    ),
) -> None:
    """Fuse a folder's images one view at a time (follow it, or --replay it) into DIR/scene.rrd."""
    from sceneopt.job.inputs import load_detector, load_estimator, resolve_models
    from sceneopt.live import LiveRecording, LiveScene

    with cli_errors(out):
        if cameras not in ("auto", "known", "unknown"):
            raise InputError(f"expected known, unknown or auto, got {cameras!r}", field="--cameras")
        if (detector is None) == (not gt_boxes):
            raise InputError("give exactly one of --detector and --gt-boxes", field="--detector")
        if not (poll > 0 and timeout >= 0):
            raise InputError(f"expected --poll > 0 and --timeout >= 0, got {poll}, {timeout}", field="--poll")
        if not folder.is_dir():
            raise InputError("image folder not found", path=folder, field="FOLDER")
        check_output(out, inputs={"FOLDER": folder}, kind="folder", overwrite=overwrite)
        images = load_image_set(folder) if replay else None
        if images is None and (folder / SCENE_CAMERA_JSON).is_file():
            images = load_image_set(folder, decode=False)  # for the dataset's models
        notes: list[str] = []
        model_map, models_dir = resolve_models(models, images, notes)
        est = load_estimator(estimator, model_map, models_dir, device=device, num_samples=samples)
        det = None if detector is None else load_detector(detector, model_map, device=device)
        if gt_boxes and not (folder / SCENE_CAMERA_JSON).is_file():
            raise InputError(
                "--gt-boxes needs a BOP scene folder (with scene_gt_info.json)", field="--gt-boxes"
            )
        out.mkdir(parents=True, exist_ok=True)
        recording = LiveRecording(out / RRD_NAME, models=model_map, connect=connect, spawn=spawn)
        for n in notes + recording.notes:
            typer.echo(f"note: {n}")
        said = len(recording.notes)
        scene = None
        source = _replay(images) if replay else None
        follower = None if replay else FolderFollower(folder, settle=min(0.5, poll))
        last_new = time.monotonic()
        names: dict[int, str] = {}
        try:
            while True:
                if source is not None:
                    batch = list(source)
                    source = None
                else:
                    batch = follower.poll()
                for view_id, name, rec in batch:
                    last_new = time.monotonic()
                    if isinstance(rec, InputError):
                        # A bad image mid-run is reported and skipped: the live scene goes on.
                        typer.echo(f"view {view_id} ({name}): skipped: {rec}")
                        continue
                    if scene is None:
                        mode = cameras
                        if mode == "auto":
                            mode = "known" if rec.camera.T_world_cam is not None else "unknown"
                        scene = LiveScene(model_map, est, det, cameras=mode, method=method)
                    scene = _add(scene, recording, view_id, name, rec, gt_boxes, model_map)
                    if scene.reports and scene.reports[-1].view_id == view_id and scene.reports[-1].added:
                        names[view_id] = name
                        write_next_view_inputs(out, scene, folder, models, names)
                if replay or (time.monotonic() - last_new >= timeout):
                    break
                time.sleep(poll)
        except KeyboardInterrupt as err:
            n = 0 if scene is None else len(scene.views)
            err.message = f"stopped: {n} views fused; {out / RRD_NAME} holds them"  # type: ignore[attr-defined]
            raise interrupted_exit(err) from None
        finally:
            recording.close()
            for n in recording.notes[said:]:  # what the run met later (a viewer gone, a step not logged)
                typer.echo(f"note: {n}")
        if scene is None:
            typer.echo(f"no image was added (nothing new in {folder} for {timeout:g} s)")
            return
        _print_objects(scene)
        typer.echo(f"recording: {out / RRD_NAME} ({recording.steps} steps on the 'view' timeline)")


def fused_image_set(folder: Path, view_ids: dict[str, int]) -> ImageSet:
    """The images a live run fused (file name -> view id), under those view ids, each read as the run
    read it: a followed plain folder may hold images it skipped (a corrupt file) or not yet added, so
    only the fused ones are read (``_one_plain_image``); a BOP scene folder is read whole."""
    if (folder / SCENE_CAMERA_JSON).is_file():
        whole = load_image_set(folder, decode=False)
        by_name = {name: im for im, name in whole.names.items()}
        read = {n: whole.records[by_name[n]] for n in view_ids if n in by_name}
        covs = {view_ids[n]: whole.camera_covariances[by_name[n]]
                for n in read if by_name[n] in whole.camera_covariances}
        where = whole.camera_file()
    else:
        where = folder / CAMERAS_JSON
        try:
            doc = json.loads(where.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError) as err:
            raise InputError(f"cannot read ({err})", path=where) from None
        if not isinstance(doc, dict) or not isinstance(doc.get("images"), dict):
            raise InputError("expected an object with 'images'", path=where, field="images")
        read = {n: _one_plain_image(folder, n, doc) for n in view_ids
                if n in doc["images"] and (folder / n).is_file()}
        whole, covs = None, {}
    missing = sorted(set(view_ids) - set(read))
    if missing:
        raise InputError(f"the live run's images {missing[:3]} are no longer in the folder", path=where)
    records = {view_ids[n]: dataclasses.replace(rec, im_id=view_ids[n]) for n, rec in read.items()}
    names = {v: n for n, v in view_ids.items()}
    if whole is not None:
        return dataclasses.replace(whole, records=records, names=names, camera_covariances=covs)
    return ImageSet(root=folder, kind="folder", scene_id=0, records=records, names=names)


def write_next_view_inputs(out: Path, scene, folder: Path, models: str | None, names: dict[int, str]) -> None:
    """DIR/scene.json, distributions.npz (the fused detections, in the live problem's index order) and
    run_inputs.json (the folder, the models, and which file each view id is: a followed folder numbers
    its views in the order they arrive, not by name), each written atomically."""
    from eprogdr.atomic_io import atomic_write_text
    from eprogdr.distribution import save_distributions
    from sceneopt.outputs.export import save_scene_json

    save_distributions(out / "distributions.npz", scene.distributions)
    save_scene_json(out / "scene.json", [scene.estimate])
    where = {
        "images": str(folder.resolve()),
        "models": models,
        "cameras": scene.cameras,
        "views": [{"view_id": v.view_id, "name": names[v.view_id]} for v in scene.views],
    }
    atomic_write_text(out / "run_inputs.json", json.dumps(where, indent=1) + "\n")


def _add(scene, recording, view_id, name, rec: ImageRecord, gt_boxes, model_map):
    """Add one image; prints its line. An image that is bad input is reported and skipped."""
    from eprogdr.bop.images import read_depth, read_rgb
    from eprogdr.estimator.dataset_predict import ground_truth_detections

    t0 = time.perf_counter()
    try:
        rgb = read_rgb(rec.rgb_path)
        depth = None
        if rec.depth_path is not None and rec.camera.depth_scale is not None:
            depth = read_depth(rec.depth_path, rec.camera.depth_scale)
        boxes = ground_truth_detections(rec, tuple(model_map)) if gt_boxes else None
        T = rec.camera.T_world_cam
        if scene.cameras == "known" and T is None:
            raise InputError(f"{name}: no T_world_cam, and the cameras are known", field="T_world_cam")
        scene.add_view(
            rgb, rec.camera.K, T, depth, view_id=view_id, name=name, detections=boxes, image_path=rec.rgb_path
        )
    except InputError as e:
        typer.echo(f"view {view_id} ({name}): skipped: {e}")
        return scene
    r = scene.reports[-1]
    t_log = recording.log(scene) if r.added else 0.0
    s = r.seconds
    status = "" if r.added else f" (not fused: {r.note})"
    typer.echo(
        f"view {view_id} ({name}): {r.n_detections} detections, {len(scene.estimate.objects)} objects, "
        f"{time.perf_counter() - t0:.2f} s (detect {s['detect']:.2f}, estimate {s['estimate']:.2f}, "
        f"fuse {s['fuse']:.2f}, log {t_log:.2f}){status}"
    )
    return scene


__all__ = ["FolderFollower", "fused_image_set", "live_command", "write_next_view_inputs"]

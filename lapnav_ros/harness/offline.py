"""The in-process run: bag -> MappingPipeline (rectify, depth, fusion) on the map frames -> map/ ->
Localizer on the held-back frames -> report. The same core objects as the nodes."""

from __future__ import annotations

import time
from pathlib import Path

from lapnav.errors import InputError
from lapnav.evaluation import QueryRecord, RunRecord
from lapnav.fusion import Status
from lapnav.localization.database import publish_map
from lapnav.pipeline import MappingPipeline, query_mask, segment_maps, write_segments

from ..progress import bar
from ..sequence import sequence_info
from .configs import RunConfigs
from .outputs import OutputBag, finish_run, map_frames


def open_recorder(out: Path, enabled: bool, camera):
    if not enabled:
        return None
    from lapnav.viz import RerunRecorder

    r = RerunRecorder(out / "run.rrd", app_id="lapnav_run_bag")
    r.log_camera(camera)
    return r


def run_offline(bag: Path, out: Path, cfg: RunConfigs, log=print, quiet: bool = False) -> dict:
    """``quiet``: no progress bar (lapnav_ros.progress, on stderr) over the map frames and the queries."""
    info = sequence_info(bag)
    if info.camera is None:
        raise InputError(f"{bag}: no /stereo/left/camera_info: the camera is unknown")
    if info.missing:
        log(f"note: bag has no {', '.join(info.missing)} (sections needing them are null)")
    n = info.num_frames if not cfg.pipeline.max_frames else min(info.num_frames, cfg.pipeline.max_frames)
    is_query = query_mask(n, cfg.pipeline.map_fraction)
    out.mkdir(parents=True, exist_ok=True)
    p = cfg.pipeline
    pipe = MappingPipeline(
        info.camera,
        cfg.depth,
        cfg.fusion,
        p.depth_source,
        cfg.rectify,
        p.instrument_mask,
        p.static_mask,
        p.detect_overlays,
    )
    rec = RunRecord()
    recorder = open_recorder(out, cfg.pipeline.rerun, info.camera.rectified_view())
    outputs = OutputBag(out / "outputs.mcap")
    queries = []
    t_start = time.perf_counter()
    progress = bar(int(n - is_query.sum()), "run-bag: mapping", quiet=quiet)
    try:
        for frame in map_frames(bag, n, is_query, rec, queries):
            i = frame.index
            res = pipe.process(frame)
            for k, v in res.ms.items():
                rec.add_ms(k, v)
            rec.add_depth(res.depth, frame.gt_depth)
            tr = res.track
            fused = tr.fused
            rec.add_quality(
                res.depth,
                res.confidence,
                tr.metrics.photo_ncc if fused else None,
                tr.metrics.residual if fused else None,
                frame.stamp,
            )
            rec.statuses[frame.stamp] = tr.message
            rec.add_instruments(res.mask, frame.gt_instrument_mask)
            if tr.status is Status.RELOCALIZED:
                rec.relocalized.add(frame.stamp)
            rec.surfel_counts.append(int(tr.num_surfels))
            if tr.tracked:
                rec.est[frame.stamp] = tr.T_map_cam
                rec.add_segment(frame.stamp, tr)
                outputs.pose(frame.stamp, tr.T_map_cam)
            outputs.depth(i, frame.stamp, res.depth)
            outputs.image(i, frame.stamp, res.left_rect)
            if recorder is not None:
                recorder.log_frame(i, frame.stamp, res.left_rect, res.depth, tr.T_map_cam if tr.tracked else None)
            progress.set_postfix_str(
                f"{tr.message}, {tr.num_surfels} surfels, {res.ms['frame_total']:.0f} ms", refresh=False
            )
            progress.update()
        progress.close()
        map_dir = out / "map"
        if not rec.est:
            raise InputError(f"{bag}: no frame could be tracked, no map to write")
        rec.end_segments(pipe.fusion)  # map segments: segment 0's poses stay in rec.est, the others apart
        # published with its localization database: the map is never written again (loading never writes)
        publish_map(map_dir, pipe.fusion.to_map_data(pipe.camera), cfg.localization)
        log(f"map: {pipe.fusion.num_surfels} surfels -> {map_dir}")
        for k in write_segments(map_dir, segment_maps(pipe.fusion, pipe.camera), cfg.localization):
            log(f"map segment {k} (not merged): -> {map_dir / 'segments' / str(k)}")
        localize_queries(map_dir, queries, info.camera, cfg, rec, outputs, recorder, log, quiet, pipe.mask_of)
    finally:
        progress.close()
        outputs.close()
    rec.add_ms("wall_s_total", (time.perf_counter() - t_start))
    return finish_run(
        out, rec, map_dir, info.gt_points, cfg.as_dict() | {"mode": "in-process", "bag": str(bag)}, recorder, log
    )


def localize_queries(
    map_dir, queries, camera, cfg, rec, outputs, recorder, log, quiet: bool = True, mask_of=None
) -> None:
    """The held-back frames through /localize's code; ``mask_of(frame)``: the pixels its query ignores."""
    if not queries:
        return
    from lapnav.localization import Localizer

    loc = Localizer.load(map_dir, cfg.localization)
    query_cam = None if camera.is_rectified else camera
    ok = 0
    for fr in bar(len(queries), "run-bag: localizing", unit="query", quiet=quiet, iterable=queries):
        r = loc.localize(fr.left, query_cam, mask=mask_of(fr) if mask_of is not None else None)
        rec.add_ms("localize_coarse", r.coarse_ms)
        rec.add_ms("localize_fine", r.fine_ms)
        rec.add_ms("localize", r.elapsed_ms)
        T = r.T_map_cam if r.success else None
        ok += T is not None
        rec.queries.append(
            QueryRecord(fr.stamp, T, fr.gt_pose, r.coarse_ms, r.fine_ms, r.elapsed_ms, r.message, len(r.retrieved))
        )
        outputs.query(fr.stamp, T)
        if recorder is not None:
            recorder.log_query(fr.index, T, None, T is not None)
    log(f"localized {ok}/{len(queries)} held-back frames")

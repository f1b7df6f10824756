"""``rresm-infer LEFT RIGHT --calib cam.yaml``: depth maps for a stereo pair, two folders of pairs, or a video.

Every SDK error and usage error ends the run with one line on stderr, ``rresm-infer: error: <message>``, and exit
status 2; files are written whole or not at all, a pair's files all together. Anything else (a bug) is one
``internal error`` line and exit status 1; set RRESM_INFER_TRACEBACK=1 to see the traceback instead. SIGINT and
SIGTERM stop the run between two library calls: the pair being written is finished or left as before, no
temporaries stay, one line says so and the exit status is 128 + the signal's number (130, 143).
"""
from __future__ import annotations

import errno
import json
import logging
import os
import re
import signal
import stat
import sys
import threading
from collections.abc import Collection, Iterator
from contextlib import contextmanager
from pathlib import Path

import click
import numpy as np

from .errors import ImageError, RRESMError
from .stream import is_video
from .formats import IMAGE_SUFFIXES, check_output_folder, file_kind, run_when_writes_end
from .images import DEFAULT_MAX_PIXELS

PROG = "rresm-infer"
EXIT_ERROR = 2
EXIT_INTERNAL = 1
PROVIDERS = ("auto", "cpu", "cuda", "tensorrt", "openvino", "openvino-bf16")

Pair = tuple[str, "np.ndarray | Path", "np.ndarray | Path", str, str]  # stem, left, right, left name, right name
Skipped = tuple[Path, str]  # a file a folder run leaves out, and why


def absolute(path: str | Path) -> str:
    """The path as --json reports every path: absolute and resolved, whatever form it was given in."""
    return str(Path(path).resolve())


class Stopped(BaseException):
    """SIGINT or SIGTERM, raised where the main thread is; a BaseException so no ``except Exception`` swallows it,
    and not KeyboardInterrupt, which click would turn into an extra blank line and "Aborted!"."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def raise_stopped(signum: int, frame: object) -> None:
    def stop() -> None:
        raise Stopped(signum)

    if not run_when_writes_end(stop):  # a pair being written is finished first
        stop()


@contextmanager
def stop_signals_raise() -> Iterator[None]:
    """SIGINT and SIGTERM raise :class:`Stopped` in the block, so cleanup (``finally``, temporaries) runs; while a
    pair's files are written the stop waits until the pair is whole (``formats.run_when_writes_end``)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, raise_stopped) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


class OneLineErrors(click.Command):
    """Turns usage errors and SDK errors into the one-line message and exit status 2, never a traceback.

    ``prog`` names the command in the message; other commands (rresm-eval) subclass this with their own name.
    """

    prog = PROG
    stopped_message = "stopped by {signal}; every output written is whole, no partial pair or temporary is left"

    def main(self, *args, **kwargs):  # type: ignore[override]
        kwargs["standalone_mode"] = False
        try:
            with stop_signals_raise():
                rc = super().main(*args, **kwargs)
        except Stopped as e:
            _fail(self.stopped_message.format(signal=signal.Signals(e.signum).name), prog=self.prog,
                  status=128 + e.signum)
        except click.exceptions.Abort:
            click.echo(f"{self.prog}: error: aborted", err=True)
            sys.exit(130)
        except click.ClickException as e:
            _fail(e.format_message(), prog=self.prog)
        except RRESMError as e:
            _fail(str(e), prog=self.prog)
        except OSError as e:
            _fail(f"{e.filename}: {e.strerror}" if e.filename else str(e), prog=self.prog)
        except ValueError as e:  # the API's argument checks (e.g. an option value it refuses)
            _fail(str(e), prog=self.prog)
        except Exception as e:
            if os.environ.get("RRESM_INFER_TRACEBACK"):
                raise
            _fail(f"{type(e).__name__}: {e} (a bug; RRESM_INFER_TRACEBACK=1 shows where)", "internal error",
                  EXIT_INTERNAL, prog=self.prog)
        sys.exit(rc if isinstance(rc, int) else 0)


def _fail(message: str, label: str = "error", status: int = EXIT_ERROR, prog: str = PROG) -> None:
    click.echo(f"{prog}: {label}: {' '.join(message.split())}", err=True)
    sys.exit(status)


def check_alpha(ctx: click.Context | None, param: click.Parameter | None, value: float) -> float:
    """stereoRectify's alpha: -1 (OpenCV's default scaling) or a blend in [0, 1]; anything else is a usage error
    rather than a silently odd rectification."""
    if value != -1 and not 0 <= value <= 1:
        raise click.BadParameter(f"{value:g} is not -1 or in 0..1", ctx=ctx, param=param)
    return value


def check_output(ctx: click.Context | None, param: click.Parameter | None, value: str) -> Path:
    """-o as a Path, refused when empty (Path("") would be the current folder) or not a writable folder, before
    any model is loaded or pair run."""
    try:
        return check_output_folder(value)
    except RRESMError as e:
        raise click.BadParameter(str(e), ctx=ctx, param=param) from None


def check_max_pixels_option(ctx: click.Context | None, param: click.Parameter | None, value: int) -> int:
    if value < 1:
        raise click.BadParameter(f"{value} is not a positive number of pixels", ctx=ctx, param=param)
    return value


def images_in(folder: Path) -> tuple[list[Path], list[Skipped]]:
    """A folder's files named as images, sorted: (those that are regular files, the others with why)."""
    images: list[Path] = []
    skipped: list[Skipped] = []
    for path in sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
        why = _not_a_file(path)
        if why is None:
            images.append(path)
        else:
            skipped.append((path, why))
    return images, skipped


def _not_a_file(path: Path) -> str | None:
    """Why ``path`` is not a regular file (links followed), in words; None when it is one."""
    try:
        st = os.stat(path)
    except OSError as e:
        if not path.is_symlink():
            return f"cannot be read ({e.strerror or e})"
        if e.errno == errno.ELOOP:
            return "a symbolic link that loops"
        if e.errno == errno.ENOENT:
            return f"a broken symbolic link (to {os.readlink(path)}, which does not exist)"
        return f"a symbolic link that cannot be followed ({e.strerror or e})"
    return None if stat.S_ISREG(st.st_mode) else f"{file_kind(st.st_mode)}, not an image file"


# Words that tell the two views apart in otherwise equal file names: (left, right), matched case-insensitively as a
# whole word of the stem (words are runs of letters and digits), e.g. Left_Image/Right_Image, 001_L/001_R, im0/im1.
SIDE_TOKENS = (("left", "right"), ("l", "r"), ("0", "1"), ("im0", "im1"))
_WORD = re.compile(r"[A-Za-z0-9]+")


def _side_key(stem: str, side: int) -> str:
    """``stem`` without its last ``side`` token (0 = left, 1 = right) and one separator beside it."""
    tokens = {pair[side] for pair in SIDE_TOKENS}
    for word in reversed(list(_WORD.finditer(stem))):
        if word.group().lower() in tokens:
            start, end = word.span()
            if start > 0:
                start -= 1  # the separator before the token ...
            elif end < len(stem):
                end += 1  # ... or, at the start of the name, the one after it
            return stem[:start] + stem[end:]
    return stem


def pair_by_name(lefts: list[Path], rights: list[Path],
                 may_lack_partner: Collection[Path] = ()) -> list[tuple[Path, Path]]:
    """Pair two folders' images by name, in the left folder's sorted order.

    Equal stems pair when both folders hold the same set of stems; otherwise stems pair once a left/right token
    (:data:`SIDE_TOKENS`) is taken out of each. Same-name pairing comes first because the token rule would misread
    folders that both hold ``x_0`` and ``x_1``. A file without a partner, or two files that would pair alike, is an
    error naming the file, unless it is one of ``may_lack_partner`` (files skipped anyway): pairing by position
    would silently match the wrong views.
    """
    same = {p.stem for p in lefts} == {p.stem for p in rights}
    keyed: list[dict[str, Path]] = []
    for side, files in enumerate((lefts, rights)):
        by_key: dict[str, Path] = {}
        for path in files:
            key = path.stem if same else _side_key(path.stem, side)
            if key in by_key:
                raise ImageError(f"would pair under the same name {key!r} as {by_key[key].name}", path)
            by_key[key] = path
        keyed.append(by_key)
    left_keys, right_keys = keyed
    unmatched = [(p, "right") for k, p in left_keys.items() if k not in right_keys]
    unmatched += [(p, "left") for k, p in right_keys.items() if k not in left_keys]
    unmatched = [(p, other) for p, other in unmatched if p not in may_lack_partner]
    if unmatched:
        path, other = unmatched[0]
        more = f" ({len(unmatched) - 1} more unmatched)" if len(unmatched) > 1 else ""
        raise ImageError(f"no {other} image has a matching name{more}", path)
    return [(path, right_keys[key]) for key, path in left_keys.items() if key in right_keys]


def folder_pairs(left: Path, right: Path) -> tuple[list[tuple[Path, Path]], list[Skipped]]:
    """Two folders' pairs by name (:func:`pair_by_name`), and the files left out with why: those that are no
    regular file (a broken or looping link, a FIFO...) and their partners. Pairing counts them, so a file whose
    partner is unreadable is named as such rather than as one without a partner."""
    (lefts, left_skipped), (rights, right_skipped) = images_in(left), images_in(right)
    if not lefts and not left_skipped:
        raise ImageError("no images in folder", left)
    stems = [p.stem for p in lefts] + [p.stem for p, _ in left_skipped]
    if len(set(stems)) != len(stems):
        raise ImageError("two left images share a stem; outputs would overwrite each other", left)
    skipped = dict(left_skipped + right_skipped)
    pairs = []
    for l, r in pair_by_name(sorted(lefts + list(dict(left_skipped))), sorted(rights + list(dict(right_skipped))),
                             may_lack_partner=skipped):
        if l not in skipped and r not in skipped:
            pairs.append((l, r))
            continue
        for path, side, partner in ((l, "right", r), (r, "left", l)):
            skipped.setdefault(path, f"its {side} partner {partner} is skipped")
    if not pairs:
        path, why = next(iter(skipped.items()))
        raise ImageError(f"no pair left to run: {len(skipped)} files skipped, the first {path}: {why}", left)
    return pairs, sorted(skipped.items())


def _input_kind(path: Path) -> str:
    return "a folder" if path.is_dir() else "a video" if is_video(path) else "an image"


def collect_pairs(left: Path, right: Path | None,
                  stacked: str | None) -> tuple[int | None, Iterator[Pair], list[Skipped]]:
    """(number of pairs if known, iterator of pairs, files a folder run leaves out) for the accepted input forms."""
    from .stream import check_video, frame_count, iter_stereo_video

    if stacked is not None:
        if right is not None:
            raise click.UsageError("with --stacked give one video (LEFT) and no RIGHT")
        if not is_video(left):
            raise ImageError(f"is {_input_kind(left)}, not a video: --stacked splits each frame of one video "
                             "into its two views", left)
        check_video(left)  # before the progress bar: a video that cannot be read is one error line
        return frame_count(left), _video_pairs(iter_stereo_video(left, stacked=stacked), left), []
    if right is None:
        raise click.UsageError("missing argument RIGHT (or use --stacked vertical|horizontal with one video)")
    missing = [p for p in (left, right) if not os.path.lexists(p)]
    if missing:
        raise ImageError("not found (no such file or folder)", missing[0])
    if _input_kind(left) != _input_kind(right):
        raise ImageError(f"is {_input_kind(left)} but {right} is {_input_kind(right)}; give two images, two "
                         "folders or two videos", left)
    if left.is_dir():
        pairs, skipped = folder_pairs(left, right)
        return len(pairs), iter((l.stem, l, r, absolute(l), absolute(r)) for l, r in pairs), skipped
    if is_video(left):
        check_video(left)
        check_video(right)
        counts = [frame_count(left), frame_count(right)]
        total = None if None in counts else min(counts)  # type: ignore[type-var]
        return total, _video_pairs(iter_stereo_video(left, right), left), []
    return 1, iter([(left.stem, left, right, absolute(left), absolute(right))]), []


def _video_pairs(frames, video: Path) -> Iterator[Pair]:
    for index, l, r in frames:
        name = f"{absolute(video)}#{index}"
        yield f"{video.stem}_{index:06d}", l, r, name, name


# The estimator's options, the same on every command that builds one (rresm-infer, rresm-stream).
ESTIMATOR_OPTIONS = (
    click.option("--calib", type=click.Path(path_type=Path), help="Stereo calibration (SCARED/OpenCV yaml, xml or "
                 "JSON, Hamlyn's calib.*.txt or their folder), or a rectified pair's (Middlebury calib.txt, an OpenCV "
                 "Q matrix, KITTI calib_cam_to_cam.txt). Without it the inputs must already be rectified."),
    click.option("--model", type=click.Path(path_type=Path), help="ONNX model (default: the installed one)."),
    click.option("--provider", type=click.Choice(PROVIDERS), default="auto", show_default=True,
                 help="Where the network runs: auto (CUDA if onnxruntime-gpu sees a GPU, else CPU), cpu, cuda, "
                      "tensorrt (fp16, engine cache), or OpenVINO's CPU runtime in f32 / bf16 (pip install "
                      "'rresm-infer[openvino]')."),
    click.option("--alpha", type=float, default=-1.0, show_default=True, callback=check_alpha,
                 help="stereoRectify alpha (-1, or 0..1)."),
    click.option("--preset", type=click.Choice(["fast", "balanced", "full"]), default=None,
                 help="Speed: the network on a smaller copy of the pair (fast, balanced), its disparity refined up to "
                      "the input size, or at the input's own size (full, the most exact).  [default: balanced]"),
    click.option("--latency-ms", type=click.FloatRange(0, min_open=True), default=None, metavar="MS",
                 help="Instead of --preset: the largest network whose measured time per pair on this machine fits "
                      "MS (measured once per image size, before the first pair)."),
    click.option("--scale", type=click.FloatRange(0, 1, min_open=True), default=None,
                 help="Instead of --preset: run the network at this fraction of the resolution, refined up to it."),
    click.option("--no-align-rows", is_flag=True,
                 help="Leave the rectified rows as they are: by default a residual vertical offset (0.1-2 px, fitted "
                      "over matched features) is removed by resampling the right view."),
    click.option("--min-confidence", type=click.FloatRange(0, 1), default=None,
                 help="Pixels below this network confidence (0..1) are not valid; 0 keeps all. Graphs without a "
                      "confidence output ignore it.  [default: 0.8]"),
    click.option("--min-network-side", type=click.IntRange(min=0), default=None,
                 help="Images whose shorter side (px) is smaller are enlarged to it for the network (at most 4x, "
                      "before --scale): it is more exact on larger disparities. 0 turns it off.  [default: the model's "
                      "metadata min_network_side, 512 for the shipped model]"),
    click.option("--target-disparity", type=click.FloatRange(min=0, min_open=True), default=None, metavar="PX",
                 help="Where the network's disparities (99th percentile) fall below PX, run the pair again enlarged "
                      "(at most 1.5x) so that they reach it: slower, more exact on small disparities (70 was "
                      "measured, docs/accuracy.md).  [default: off]"),
    click.option("--no-range-check", is_flag=True,
                 help="Skip the smaller second pass that runs when the first looks partly beyond the network's "
                      "disparity range (much of it unconfident, or near the range's top) and takes the pixels it "
                      "finds beyond out of the valid ones."),
)


# Video commands (rresm-infer on a video, rresm-stream): the network on every K-th frame, warm frames between.
WARM_START_OPTION = click.option(
    "--warm-start", type=click.IntRange(min=1), default=None, metavar="K",
    help="Video: run the network on at least every K-th frame and refine its disparity, moved along the optical "
         "flow, on the frames between (faster, less exact: docs/speed.md); also when a refined frame's confidence "
         "drops.  "
         "[default: the network on every frame]")


def estimator_options(command):
    """Adds ESTIMATOR_OPTIONS to a click command; :func:`build_estimator` takes what they parse."""
    for option in reversed(ESTIMATOR_OPTIONS):
        command = option(command)
    return command


def check_speed_options(preset: str | None, latency_ms: float | None, scale: float | None) -> None:
    speed = [name for name, value in (("--preset", preset), ("--latency-ms", latency_ms), ("--scale", scale))
             if value is not None]
    if len(speed) > 1:
        raise click.UsageError(f"give one of --preset, --latency-ms and --scale, not {' and '.join(speed)}")


def build_estimator(calib, model, provider, alpha, preset, latency_ms, scale, no_align_rows, min_confidence,
                    min_network_side, target_disparity, no_range_check, **more):
    """The DepthEstimator the options ask for (``more``: the command's own estimator arguments)."""
    from .estimator import DEFAULT_MIN_CONFIDENCE, DepthEstimator

    check_speed_options(preset, latency_ms, scale)
    return DepthEstimator(
        model=model, calibration=calib, providers=provider, alpha=alpha, preset=preset, latency_ms=latency_ms,
        scale=scale, align_rows=not no_align_rows,
        min_confidence=DEFAULT_MIN_CONFIDENCE if min_confidence is None else min_confidence,
        min_network_side=min_network_side, target_disparity=target_disparity, range_check=not no_range_check,
        **more)


def quiet_sdk_log() -> None:
    """The commands print warnings themselves (or put them in the JSON); without a handler Python's last-resort
    handler would print them a second time."""
    sdk_log = logging.getLogger("rresm_infer")
    if not any(isinstance(h, logging.NullHandler) for h in sdk_log.handlers):
        sdk_log.addHandler(logging.NullHandler())


@click.command(cls=OneLineErrors, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="rresm-infer", prog_name=PROG)
@click.argument("left", type=click.Path(path_type=Path))
@click.argument("right", type=click.Path(path_type=Path), required=False)
@click.option("-o", "--output", type=str, default="rresm_out", show_default=True, callback=check_output,
              help="Output folder.")
@estimator_options
@click.option("--focal-px", type=float,
              help="Focal length (px) of already-rectified inputs, for depth without --calib.")
@click.option("--baseline-mm", type=float, help="Baseline (mm) of already-rectified inputs, with --focal-px.")
@click.option("--doffs-px", type=float,
              help="x-difference of the principal points (cx1 - cx0, px; Middlebury's doffs) of already-rectified "
                   "inputs, with --focal-px: depth = f * B / (d + doffs).  [default: 0]")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON summary on stdout (no progress bar).")
@click.option("--save-rectified", is_flag=True, help="Also write the rectified pair.")
@click.option("--ply", is_flag=True, help="Also write a coloured point cloud (.ply, mm).")
@click.option("--no-alignment-check", is_flag=True,
              help="Skip the check that the rectified rows line up (it warns when the calibration does not fit).")
@click.option("--stacked", type=click.Choice(["vertical", "horizontal"]),
              help="LEFT is one video with both views per frame (vertical: left on top, as SCARED rgb.mp4).")
@click.option("--depth-scale", type=click.FloatRange(0, min_open=True), default=256.0, show_default=True,
              help="The uint16 depth PNG holds round(mm x this), up to 65535 / this mm (deeper: 0): 16 for scenes "
                   "up to 4 m. Recorded in the PNG's tEXt chunk 'scale' and in --json.")
@click.option("--max-pixels", type=int, default=DEFAULT_MAX_PIXELS, show_default=True,
              callback=check_max_pixels_option,
              help="Largest image (width x height, per view) accepted; the network needs ~1.3 KB of memory a pixel.")
@click.option("--ray", "use_ray", is_flag=True,
              help="Run the pairs on a local Ray started for the job, in parallel workers; a re-run of the same job "
                   "resumes it (pip install 'rresm-infer[ray]'; docs/ray.md).")
@click.option("--ray-address", metavar="ADDRESS",
              help="Like --ray, on the existing Ray cluster at ADDRESS (e.g. ray://head:10001, or auto).")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Ray workers, each with its own model.  [default: the CPUs / --threads-per-worker]")
@click.option("--threads-per-worker", type=click.IntRange(min=1), default=None, metavar="T",
              help="The network's threads in each Ray worker, or in the one serial run.  [default: 1 on Ray; "
                   "onnxruntime's own choice in a serial run]")
@WARM_START_OPTION
def main(left, right, output, focal_px, baseline_mm, doffs_px, as_json, save_rectified, ply, no_alignment_check,
         stacked, depth_scale, max_pixels, use_ray, ray_address, workers, threads_per_worker, warm_start,
         **estimator) -> None:
    """Depth in millimetres from a stereo endoscope pair: LEFT RIGHT images, folders of images, or videos.

    Folders pair by file name: the same names on both sides, or names that differ only by a left/right word
    (left/right, L/R, 0/1, im0/im1; e.g. Left_Image.png + Right_Image.png, 001_L.png + 001_R.png)."""
    from tqdm import tqdm

    from .warm_start import WarmStart
    from .writers import summary, write_outputs

    quiet_sdk_log()
    if (focal_px is None) != (baseline_mm is None):
        raise click.UsageError("give both --focal-px and --baseline-mm, or neither")
    if doffs_px is not None and focal_px is None:
        raise click.UsageError("--doffs-px needs --focal-px and --baseline-mm")
    if estimator["calib"] is not None and focal_px is not None:
        raise click.UsageError("--focal-px/--baseline-mm are for rectified inputs; they conflict with --calib")
    check_speed_options(estimator["preset"], estimator["latency_ms"], estimator["scale"])
    on_ray = use_ray or ray_address is not None
    if workers is not None and not on_ray:
        raise click.UsageError("--workers needs --ray or --ray-address")
    total, pairs, skipped = collect_pairs(left, right, stacked)
    for path, why in skipped:  # on stderr even with --json: a log shows what a run left out
        click.echo(f"{PROG}: warning: skipped {path}: {why}", err=True)
    # A video's frames share cameras and calibration: its first frame's row fit serves every later frame.
    from_video = stacked is not None or is_video(left)
    if warm_start is not None and not from_video:
        raise click.UsageError("--warm-start is for a video: its frames follow each other")
    if warm_start is not None and on_ray:
        raise click.UsageError("--warm-start needs one video's frames in order: not with --ray")
    options = dict(estimator, focal_px=focal_px, baseline_mm=baseline_mm, doffs_px=doffs_px,
                   alignment_check=not no_alignment_check, max_pixels=max_pixels)
    if on_ray:
        from .ray_batch import run_on_ray

        run_on_ray(pairs, total, options, output=output, address=ray_address, workers=workers,
                   threads=threads_per_worker or 1, save_rectified=save_rectified, ply=ply, depth_scale=depth_scale,
                   stacked=stacked, from_video=from_video, skipped=skipped, as_json=as_json)
        return
    estimator = build_estimator(**options, intra_op_threads=threads_per_worker)
    report = []
    progress = tqdm(pairs, total=total, unit="pair", file=sys.stderr, disable=as_json or total == 1)
    video_rows = None
    predict = estimator.predict if warm_start is None else WarmStart(estimator, warm_start).predict
    for stem, l, r, l_name, r_name in progress:
        result = predict(l, r, rows=video_rows)
        if from_video and video_rows is None:
            video_rows = result.rows
        written = write_outputs(result, output, stem, save_rectified=save_rectified, ply=ply, depth_scale=depth_scale)
        report.append(report_pair(progress, stem, l_name, r_name, written, summary(result, depth_scale), output,
                                  as_json))
    if as_json:
        click.echo(json.dumps(job_summary(output, estimator.model_path, estimator.providers, report, skipped),
                              indent=2, allow_nan=False))


def report_pair(progress, stem: str, l_name: str, r_name: str, written: list[Path], stats: dict, output: Path,
                as_json: bool) -> dict:
    """One pair's entry of --json; without --json its warnings and one line about it are printed."""
    entry = {"left": l_name, "right": r_name, "files": [absolute(p) for p in written], **stats}
    if not as_json:
        for w in stats["warnings"]:
            progress.write(f"{PROG}: warning: {stem}: {w}", file=sys.stderr)
        depth = entry["depth_mm"]
        depth_text = (f"median depth {depth['median']:.1f} mm, {depth['valid_fraction']:.0%} valid"
                      if depth["median"] is not None else "no depth")
        progress.write(f"{stem}: {depth_text}; {len(written)} files in {output}", file=sys.stdout)
    return entry


def job_summary(output: Path, model: Path, providers, report: list[dict], skipped: list[tuple[Path, str]]) -> dict:
    """The --json document's common part: ``skipped`` holds the folder entries left out and why."""
    return {"output": absolute(output), "model": absolute(model), "providers": list(providers), "pairs": report,
            # The folder resolved, not the link itself: a looping link has nothing to resolve to.
            "skipped": [{"path": str(Path(absolute(path.parent)) / path.name), "reason": why}
                        for path, why in skipped]}


if __name__ == "__main__":
    main()

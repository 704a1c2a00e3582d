"""Command-line interface: ``geoanim encode | decode | eval | info``.

The CLI is an edge: it parses flags, calls the library and prints.  Errors in input become one
line ``geoanim: error: <file>: <what is wrong>`` and exit status 2; internal errors exit 1 with a
short message (the traceback only with ``--debug``).  Data goes to stdout only when stdout is the
output; summaries go to stderr.  Batches (several inputs) run in worker processes (``-j N``); the
workers only compute and hand back bytes, the main process writes every output atomically and prints
the summary lines in input order, so an interrupted batch (Ctrl-C, SIGTERM) leaves no partial file.
"""

from __future__ import annotations

import contextlib
import io
import os
import signal
import sys
import time
import traceback

import click

from . import __version__, batch
from .errors import GeoanimError, set_quiet, warnings_once
from .fileio import (Interrupted, clear_stop, read_bytes, request_stop, same_file, stop_requested,
                     write_bytes_atomic)
from .io.multi import decode_job, encode_output_kind, encode_outputs   # glTF models, .bvh, N animations

EXIT_OK, EXIT_INTERNAL, EXIT_BAD_INPUT = 0, 1, 2


class _State:
    debug = False
    quiet = False


def _set_quiet(ctx, param, value):
    if value:
        _State.quiet = True
        set_quiet(True)


def _set_debug(ctx, param, value):
    if value:
        _State.debug = True


def _common_options(f):
    """``-q`` and ``--debug``, accepted before or after the command name."""
    f = click.option("--debug", is_flag=True, expose_value=False, callback=_set_debug,
                     help="Show the traceback of internal errors.")(f)
    f = click.option("-q", "--quiet", is_flag=True, expose_value=False, callback=_set_quiet,
                     help="Print nothing but errors.")(f)
    return f


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, "--version", prog_name="geoanim")
@_common_options
def cli():
    """geoanim: skeletal animation codec with per-bone geodesic interpolation.

    Keyframes are joined with the exp and log of an invariant Riemannian metric on
    SO(3) fitted per bone: a C1 curve with fitted key velocities (default) or the
    piecewise geodesic.  Exit status: 0 success, 2 bad input or usage, 1 internal error.
    """


# ---------------------------------------------------------------------------
# Small shared helpers
# ---------------------------------------------------------------------------


def _say(msg: str = "") -> None:
    """A line on stderr (summaries, notes); silenced by -q."""
    if not _State.quiet:
        print(msg, file=sys.stderr, flush=True)


def _out(msg: str = "") -> None:
    """A line of data on stdout."""
    sys.stdout.write(msg + "\n")
    sys.stdout.flush()


def _name(path: str) -> str:
    return "stdin" if path == "-" else path


def _out_name(path: str) -> str:
    return "stdout" if path == "-" else path


def _dumps(obj) -> str:
    """One line of strict JSON (:func:`geoanim.jsonio.dumps_line`; NumPy is loaded on use)."""
    from .jsonio import dumps_line
    return dumps_line(obj)


def _float_list(ctx, param, value):
    if value is None:
        return None
    try:
        vals = tuple(float(v) for v in value.split(",") if v.strip() != "")
    except ValueError:
        raise click.BadParameter(f"{value!r} is not a comma-separated list of numbers")
    if not vals or any(not (v > 0) for v in vals):
        raise click.BadParameter(f"{value!r}: give positive numbers, e.g. 2,4,8")
    return vals


def _int_list(ctx, param, value):
    vals = _float_list(ctx, param, value)
    if vals is None:
        return None
    if any(v != int(v) for v in vals):
        raise click.BadParameter(f"{value!r}: steps are whole numbers of frames, e.g. 2,4,8")
    return tuple(int(v) for v in vals)


def _method_list(ctx, param, value):
    """``m1,m2,...``; a fixed-metric method ``geodesic:BETA,GAMMA,SIDE`` keeps its
    own three comma-separated fields."""
    if value is None:
        return None
    from .evaluate.methods import split_methods
    vals = split_methods(value)
    if not vals:
        raise click.BadParameter("give at least one method name")
    return tuple(vals)


def _metric_arg(ctx, param, value):
    """``BETA,GAMMA,SIDE`` -> (beta, gamma, side) with side "left" or "right"."""
    if value is None:
        return None
    parts = [p.strip() for p in value.split(",")]
    if len(parts) != 3:
        raise click.BadParameter(f"{value!r}: expected BETA,GAMMA,SIDE, e.g. 1.2,0.8,left")
    try:
        beta, gamma = float(parts[0]), float(parts[1])
    except ValueError:
        raise click.BadParameter(f"{value!r}: BETA and GAMMA must be numbers")
    if not (beta > 0 and gamma > 0):
        raise click.BadParameter(f"{value!r}: BETA and GAMMA must be positive")
    from .curves.keys import parse_side          # the one side parser (NumPy loaded on use)
    try:
        side = ("left", "right")[parse_side(parts[2])]
    except GeoanimError:
        raise click.BadParameter(f"{value!r}: SIDE is left or right") from None
    return (beta, gamma, side)


_amount_arg = batch.amount_option   # --max-error / --shell: bad values are usage errors


def _animation_arg(value):
    """glTF animation selector, passed on as given: the reader takes a name first and
    a string of digits that is no animation's name as an index (docs/gltf.md)."""
    return value


def _interp_modes() -> list:
    """Names of the geodesic-family modes (``curves.interpolation.GEODESIC_MODES``)."""
    try:
        from .curves.interpolation import GEODESIC_MODES
        modes = list(GEODESIC_MODES)
        if modes:
            return modes
    except Exception:
        pass
    return ["geodesic"]


class _ModeChoice(click.Choice):
    """A click.Choice whose choices are read when used (help, parsing), not at import."""

    def __init__(self):
        super().__init__(["geodesic"])

    @property
    def choices(self):
        return tuple(_interp_modes())

    @choices.setter
    def choices(self, value):
        pass


def _worker_count(n):
    if n is not None:
        return n
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


_check_writable_folder = batch.check_writable_folder


def _write(out: str, data: bytes, inputs) -> None:
    """Atomic write of one output; OS errors become GeoanimError (exit 2)."""
    try:
        write_bytes_atomic(out, data, inputs=tuple(i for i in inputs if i))
    except GeoanimError as e:
        raise e.with_path(out)
    except BrokenPipeError:
        raise
    except OSError as e:
        raise GeoanimError(f"cannot write: {e.strerror or e}", out) from None


def _stdout_is_terminal() -> bool:
    try:
        return sys.stdout.isatty()
    except (AttributeError, ValueError):
        return False


def _same_file(a: str, b: str) -> bool:
    return a != "-" and b != "-" and same_file(a, b)


_plan_outputs = batch.plan_outputs


# ---------------------------------------------------------------------------
# Running jobs (in-process, or in worker processes for batches)
# ---------------------------------------------------------------------------


def _job_result(fn, job, capture: bool):
    """Run ``fn(job)``; never raises for errors (returns them), only for interrupts."""
    t0 = time.perf_counter()
    buf = io.StringIO() if capture else None
    res = {"ok": False}
    try:                                    # each warning line once per input
        with warnings_once(), (contextlib.redirect_stderr(buf) if capture else contextlib.nullcontext()):
            res = fn(job)
            res["ok"] = True
    except GeoanimError as e:
        res = {"ok": False, "kind": "bad", "message": str(e.with_path(_name(job["input"])))}
    except Exception as e:  # internal error
        res = {"ok": False, "kind": "internal", "message": f"{type(e).__name__}: {e}",
               "traceback": traceback.format_exc()}
    res["elapsed_s"] = time.perf_counter() - t0
    res["stderr"] = buf.getvalue() if buf is not None else ""
    return res


def _pool_call(args):
    fn, index, job = args
    return index, _job_result(fn, job, capture=True)


_HELD = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def _signals_held():
    """Block SIGINT and SIGTERM in this block; a signal that came meanwhile is
    delivered (as KeyboardInterrupt) when it ends."""
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, _HELD)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _worker_init(quiet: bool, debug: bool):
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # the main process handles Ctrl-C
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if hasattr(signal, "pthread_sigmask"):         # forked while _signals_held()
        signal.pthread_sigmask(signal.SIG_UNBLOCK, _HELD)
    _State.quiet, _State.debug = quiet, debug
    set_quiet(quiet)


def _run_jobs(fn, jobs, workers: int, handle, label: str) -> None:
    """Run ``fn`` over ``jobs`` and call ``handle(job, result)`` for each as soon as
    it is done (it writes the output) ; ``handle`` returns a callable that prints
    the job's lines, and these are called in input order."""
    from .progress import Progress
    bar = Progress(label, total=len(jobs))
    try:
        if workers <= 1 or len(jobs) <= 1:
            if len(jobs) == 1:  # the library reports its own progress (percent of the encode)
                bar.label = f"{label} {os.path.basename(_name(jobs[0]['input']))}"
                job = dict(jobs[0], progress=bar)
                res = _job_result(fn, job, capture=False)
                bar.close()
                handle(job, res)()
                return
            for job in jobs:
                res = _job_result(fn, job, capture=False)
                bar.clear()
                handle(job, res)()
                bar.advance()
            return
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed
        from concurrent.futures.process import BrokenProcessPool
        pending, nxt, ex = {}, 0, None
        try:
            # Ctrl-C / SIGTERM while the workers are forked could be swallowed by an
            # at-fork handler: hold the signals until every worker is started.
            with _signals_held():
                ex = ProcessPoolExecutor(min(workers, len(jobs)),
                                         mp_context=multiprocessing.get_context(),
                                         initializer=_worker_init,
                                         initargs=(_State.quiet, _State.debug))
                futs = {ex.submit(_pool_call, (fn, i, j)): i for i, j in enumerate(jobs)}
            for fut in as_completed(futs):
                i = futs[fut]
                try:
                    res = fut.result()[1]
                except BrokenProcessPool:
                    res = {"ok": False, "kind": "internal", "elapsed_s": 0.0, "stderr": "",
                           "message": "a worker process died (killed, or out of memory?)"}
                pending[i] = handle(jobs[i], res)
                bar.clear()
                while nxt in pending:
                    pending.pop(nxt)()
                    nxt += 1
                bar.advance()
            ex.shutdown(wait=True)
        except BaseException:
            # stop now: kill the workers (the executor has no public way before 3.14)
            procs = list((getattr(ex, "_processes", None) or {}).values()) if ex else []
            for proc in procs:
                try:
                    proc.terminate()
                except Exception:
                    pass
            for proc in procs:
                try:
                    proc.join(timeout=2)
                except Exception:
                    pass
            if ex is not None:
                ex.shutdown(wait=False, cancel_futures=True)
            bar.clear()
            for i in sorted(pending):  # outputs already written: still say so, in order
                pending[i]()
            raise
    finally:
        bar.close()


class _Tally:
    """Exit status of a batch: 0, 2 if every failure was bad input, 1 if any internal."""

    def __init__(self):
        self.bad = self.internal = 0

    def fail(self, res) -> None:
        if res.get("kind") == "bad":
            self.bad += 1
            print(f"geoanim: error: {res['message']}", file=sys.stderr, flush=True)
        else:
            self.internal += 1
            if _State.debug and res.get("traceback"):
                sys.stderr.write(res["traceback"])
            where = res.get("where")
            print(f"geoanim: internal error: {where + ': ' if where else ''}{res['message']}"
                  " (run with --debug for the traceback)", file=sys.stderr, flush=True)

    def error(self, exc: GeoanimError) -> None:
        self.fail({"kind": "bad", "message": str(exc)})

    @property
    def status(self) -> int:
        return EXIT_INTERNAL if self.internal else (EXIT_BAD_INPUT if self.bad else EXIT_OK)

    def summary(self, total: int) -> int:
        """With several inputs and any failure, the closing line ``geoanim: N of M inputs
        failed`` on stderr (also with -q: it is about errors); returns :attr:`status`."""
        failed = self.bad + self.internal
        if total > 1 and failed:
            print(f"geoanim: {failed} of {total} inputs failed", file=sys.stderr, flush=True)
        return self.status


def _replay_stderr(res) -> None:
    if res.get("stderr"):
        sys.stderr.write(res["stderr"])
        sys.stderr.flush()


# ---------------------------------------------------------------------------
# info
# ---------------------------------------------------------------------------


def _info_record(path: str, animation, fps) -> dict:
    from .io.formats import info_record
    return info_record(path, animation, fps)


def _fmt_fps(fps) -> str:
    return "?" if fps is None else f"{round(float(fps), 3):g}"


def _info_text(rec: dict) -> str:
    fmt = {"bvh": "BVH", "gltf": "glTF", "glb": "GLB", "geoanim": "geoanim"}[rec["format"]]
    lines = [f"{rec['file']}: {fmt}, {rec['joints']} joints, {rec['frames']} frames at "
             f"{_fmt_fps(rec['fps'])} fps, {rec['duration_s']:.3f} s"]
    c = rec["channels"]
    lines.append(f"  animated joints: rotation {c['rotation']}, translation {c['translation']},"
                 f" scale {c['scale']}")
    rp = rec.get("root_parent")
    if rp:
        lines.append(f"  above the root: {rp['name'] or 'a node'!s} (scale {rp['scale']:.4g}, rotation"
                     f" {rp['rotation_deg']:.1f} deg), kept for BVH and skeleton-only glTF output")
    if rec.get("time_grid"):
        from .io.formats import time_grid_text
        lines.append("  " + time_grid_text(rec["time_grid"]))
    if rec["format"] == "geoanim":
        extra = []
        for k in ("keyframes", "key_times", "bits", "objective", "interp", "version"):  # key_times: per-bone or per-clip
            if rec.get(k) is not None and not isinstance(rec[k], (dict, list)):
                extra.append(f"{k} {rec[k]}")
        if extra:
            lines.append("  " + ", ".join(extra))
        kr = rec.get("key_rates")                     # smooth-mode key-velocity rules
        if isinstance(kr, dict) and any(kr.values()):
            lines.append("  key velocities: " + ", ".join(f"{k} {v}" for k, v in kr.items() if v)
                         + " (keyed bones)")
    if "animations" in rec:
        anims = rec["animations"]
        lines.append(f"  animations: {len(anims)}"
                     + (f" (shown: {rec.get('animation_index', 0)})" if anims else ""))
        for a in anims:
            dur = "?" if a["duration_s"] is None else f"{a['duration_s']:.3f} s"
            lines.append(f"    {a['index']}: {a['name']!r}, {a['channels']} channels,"
                         f" up to {a['keyframes']} keys per channel, {dur}")
    return "\n".join(lines)


@cli.command()
@click.argument("files", nargs=-1, required=True, metavar="FILE...")
@click.option("--json", "as_json", is_flag=True,
              help="One JSON object per file (one per line) on stdout.")
@click.option("--animation", metavar="NAME|INDEX",
              help="glTF: the animation to describe (default: the first).")
@click.option("--fps", type=click.FloatRange(min=0, min_open=True), metavar="F",
              help="glTF: sampling rate used to count frames.")
@_common_options
def info(files, as_json, animation, fps):
    """Describe animation files: format, joints, frames, rate, animated channels.

    Reads BVH, glTF/GLB (lists its animations) and .geoanim containers.
    """
    tally = _Tally()
    files = batch.expand_inputs(files, batch.FOLDER_INPUTS["info"])[0]
    for path in files:
        try:
            rec = _info_record(path, _animation_arg(animation), fps)
        except GeoanimError as e:
            tally.error(e.with_path(_name(path)))
            continue
        except Exception as e:
            tally.fail({"kind": "internal", "message": f"{type(e).__name__}: {e}",
                        "traceback": traceback.format_exc(), "where": _name(path)})
            continue
        if as_json:
            _out(_dumps(rec))
        else:
            _out(_info_text(rec))
    return tally.status


# ---------------------------------------------------------------------------
# encode
# ---------------------------------------------------------------------------


def _writer(tally, protect, done):
    """A ``_run_jobs`` handler: write the job's output (never over its input or
    the paths in ``protect``), then, in input order, replay the worker's
    stderr and report a failure to ``tally`` or call ``done(job, res)``."""
    def handle(job, res):
        if res["ok"]:
            try:
                if job.get("subdir"):      # a mirrored sub-folder of a folder input
                    try:
                        os.makedirs(os.path.dirname(job["output"]), exist_ok=True)
                    except OSError as e:
                        raise GeoanimError(f"cannot create the output folder: {e.strerror or e}",
                                           os.path.dirname(job["output"])) from None
                _write(job["output"], res["data"], (job["input"],) + tuple(protect))
            except GeoanimError as e:
                res = {"ok": False, "kind": "bad", "message": str(e), "stderr": res.get("stderr")}

        def emit():
            _replay_stderr(res)
            if not res["ok"]:
                res.setdefault("where", _name(job["input"]))
                tally.fail(res)
                return
            done(job, res)
        return emit
    return handle


def _encode_job(job) -> dict:
    from .format.contents import MAGIC
    from .io.formats import read_clip
    inp = job["input"]
    data = read_bytes(inp)
    if (reencoded := data.startswith(MAGIC)) and not job.get("force"):   # generation loss
        raise GeoanimError(batch.REENCODE_REFUSED, _name(inp))
    if (res := encode_outputs(job, data, _name(inp))) is not None:      # sets job["animation"]
        return res
    clip = read_clip(inp, animation=job["animation"], fps=job["fps"], data=data)
    source_bytes = len(data)
    from .io.formats import animation_bytes
    anim_bytes = animation_bytes(data, clip)     # what the ratio divides (None: the whole file)
    del data                       # memory: the parsed clip is all the encoder needs
    from .encoder import encode as codec
    try:
        blob, report = codec.encode_clip(clip, progress=job.get("progress"), **job["options"])
    except GeoanimError as e:
        raise e.with_path(_name(inp))
    return {"data": blob, "report": report, "source_bytes": source_bytes,
            "source_animation_bytes": anim_bytes, "reencoded": reencoded}


def _ratio(res) -> tuple:
    """(bytes divided: the source's animation data, else the whole file; ``"12.3x"``)."""
    src, out = res.get("source_animation_bytes") or res["source_bytes"], len(res["data"])
    return src, (f"{src / out:.1f}x" if out else "inf")


def _err_pair(block) -> str:
    try:
        return f"worst {float(block['q_rot_deg_max']):.3g} / mean {float(block['q_rot_deg']):.3g} deg"
    except (KeyError, TypeError, ValueError):
        return "?"


def _err_deg(block) -> str:
    try:
        return f"{float(block['q_rot_deg']):.2f}"
    except (KeyError, TypeError, ValueError):
        return "?"


def _encode_summary(job, res) -> str:
    r = res["report"]
    out = len(res["data"])
    src, ratio = _ratio(res)
    src = f"animation data {src}" if res.get("source_animation_bytes") else f"{src}"
    me = r.get("bounded")
    worst = ""
    if r.get("error_max") is not None:      # worst error (frame, joint) beside the mean
        worst = (f"worst {r['error_metric']} error {r['error_max']:.4g} (frame {r['error_frame']}, "
                 f"{r['error_joint']})" + (f" <= {r['max_error']:.4g}" if r.get("max_error") is not None
                                           else "")
                 + f", mean {r['error_mean']:.4g} {r['error_units']}, ")
    if isinstance(me, dict):      # achieved maximum error vs the bound
        return (f"{_name(job['input'])} -> {_out_name(job['output'])}: {r.get('bones', '?')} bones, "
                f"{r.get('frames', '?')} -> {r.get('keyframes', '?')} keys (slerp "
                f"{me.get('keyframes_slerp', '?')}"
                + (f"; per-bone {me['key_tracks']['per-bone']} of {me['key_tracks']['per-clip']} key-tracks"
                   if me.get("key_times") == "per-bone" else "")     # per-bone key times
                + f"), {src} -> {out} B ({ratio}), {worst}rot {_err_pair(r.get('decoded'))}"
                f"{batch.REENCODE_NOTE if res.get('reencoded') else ''}, {res['elapsed_s']:.1f} s")
    line = (f"{_name(job['input'])} -> {_out_name(job['output'])}: {r.get('bones', '?')} bones, "
            f"{r.get('frames', '?')} -> {r.get('keyframes', '?')} keys, {src} -> {out} B ({ratio}), "
            f"rot {_err_pair(r.get('decoded'))} {r.get('interp', 'geodesic')} "
            f"(slerp {_err_deg(r.get('slerp'))}{batch.REENCODE_NOTE if res.get('reencoded') else ''}), {worst}"
            f"{res['elapsed_s']:.1f} s")
    db = r.get("default_bound")
    if db is not None and r.get("error_max") is not None and r["error_max"] > db:
        line += (f"\ngeoanim: warning: {_name(job['input'])}: worst {r['error_metric']} error "
                 f"{r['error_max']:.4g} exceeds the default bound {db:.4g} {r['error_units']}; "
                 f"without --step/--rate (or with --max-error) the encoder bounds it")
    return line


@cli.command()
@click.argument("inputs", nargs=-1, required=True, metavar="INPUT...")
@click.option("-o", "--output", required=True, metavar="OUTPUT",
              help="Output .geoanim file, - for stdout, or a folder (required for several inputs).")
@click.option("--step", type=click.IntRange(min=1), metavar="K",
              help="A keyframe every K frames (default: keys chosen for --max-error 0.1%).")
@click.option("--rate", type=click.FloatRange(min=0, max=1, min_open=True), metavar="S",
              help="Keep this fraction of the frames as keyframes, 0 < S <= 1 (instead of --step).")
@click.option("--objective", type=click.Choice(["rot", "pos", "hybrid"]), default="hybrid",
              show_default=True, help="Error the per-bone metric fit minimises.")
@click.option("--bits", type=click.IntRange(min=8, max=32), default=16, show_default=True,
              metavar="B", help="Bits per stored rotation component: 8 to 16, or 32.")
@click.option("--animation", metavar="NAME|INDEX", multiple=True, help="glTF: an animation to encode (repeatable).")
@click.option("--fps", type=click.FloatRange(min=0, min_open=True), metavar="F",
              help="glTF: sampling rate of the source (BVH keeps its own).")
@click.option("--interp", type=_ModeChoice(), default=None,
              help="Interpolation between keyframes: smooth (default; C1, fitted key rates) or "
                   "geodesic (piecewise; the default with --max-error, which needs it).")
@click.option("--json", "as_json", is_flag=True,
              help="One JSON report per input on stdout; with -o - on stderr, instead of the"
                   " summary line.")
@click.option("--force", is_flag=True,
              help="Encode a .geoanim input again (refused without: generation loss).")
@click.option("-j", "--jobs", type=click.IntRange(min=1), metavar="N",
              help="Worker processes for several inputs (default: the core count).")
@click.option("--max-error", "max_error", metavar="E", callback=_amount_arg,
              help="Choose keyframes so the decoded error stays <= E on every frame (vv/pos: file "
                   "units or P% of the skeleton height; rot: degrees; default 0.1% without "
                   "--step/--rate/--interp). Not with --step/--rate.")
@click.option("--error-metric", "error_metric", type=click.Choice(["vv", "rot", "pos"]), default="vv",
              show_default=True, help="Error bounded by --max-error.")
@click.option("--shell", "shell", metavar="D", callback=_amount_arg,
              help="vv: distance of the virtual vertices, file units or P% (default 2%).")
@click.option("--meshopt", is_flag=True, help=".glb/.gltf output: animation data compressed with "
              "EXT_meshopt_compression (required; runtimes need a meshopt decoder; docs/glb-output.md).")
@click.option("--cubic", is_flag=True, help=".glb/.gltf output: CUBICSPLINE samplers where they take "
              "fewer bytes (three.js plays them; Blender 3.4 drops the tangents; docs/gltf.md).")
@click.option("--container", "version", type=click.Choice(["1", "3"]), default=None,
              help="Container version (default 3 for a vv bound, else 1; docs/format.md).")
@_common_options
def encode(inputs, output, step, rate, objective, bits, animation, fps, interp, as_json, jobs,
           max_error=None, error_metric="vv", shell=None, force=False, version=None, meshopt=False,
           cubic=False):
    """Encode BVH or glTF/GLB clips into .geoanim containers.

    One summary line per input on stderr; outputs are written atomically.
    """
    if step is not None and rate is not None:
        raise click.UsageError("give --step or --rate, not both")
    if output == "-" and _stdout_is_terminal():
        raise click.UsageError("refusing to write binary .geoanim data to a terminal:"
                               " redirect stdout or use -o FILE")
    if max_error is not None and error_metric == "rot" and max_error.endswith("%"):
        raise click.BadParameter(f"{max_error!r}: a percentage (of the skeleton height) is for the"
                                 " vv and pos metrics; rot takes degrees", param_hint="'--max-error'")
    inputs, rels = batch.expand_inputs(inputs, batch.FOLDER_INPUTS["encode"], skip=output)
    kind = encode_output_kind(output, len(inputs) > 1 or output.endswith(("/", os.sep)) or os.path.isdir(output))
    outs = _plan_outputs(inputs, output, "geoanim", rels)
    if max_error is None and step is None and rate is None and interp is None:
        from .encoder.encode import DEFAULT_MAX_ERROR_REL      # bounded by default
        max_error = f"{100.0 * DEFAULT_MAX_ERROR_REL:g}%"
    if interp is None:            # --max-error (the default) bounds the piecewise mode
        interp = "geodesic" if max_error is not None else "smooth"
    options = {"step": step, "rate": rate, "objective": objective, "bits": bits, "interp": interp,
               "version": None if version is None else int(version)}
    if max_error is not None:
        if step is not None or rate is not None:
            raise click.UsageError("give --max-error or --step/--rate, not both")
        options.update(max_error=max_error, error_metric=error_metric, shell=shell)
    elif shell is not None:
        raise click.UsageError("--shell needs --max-error (or no --step/--rate/--interp)")
    for flag, on in (("--meshopt", meshopt), ("--cubic", cubic)):
        if on and kind not in ("glb", "gltf"):
            raise click.UsageError(f"{flag} applies to .glb / .gltf output")
    jobs_ = [{"input": i, "output": o, "animation": tuple(animation), "fps": fps, "kind": kind,
              "options": options, "force": force, "subdir": r is not None, "meshopt": meshopt,
              "cubic": cubic}
             for i, o, r in zip(inputs, outs, rels)]
    tally = _Tally()

    def done(job, res):
        if not (as_json and job["output"] == "-"):
            _say(res["summary"] % res["elapsed_s"] if "summary" in res else _encode_summary(job, res))
        if as_json:
            rec = {"input": job["input"], "output": job["output"],
                   "source_bytes": res["source_bytes"],
                   "source_animation_bytes": res["source_animation_bytes"],
                   "ratio": round(_ratio(res)[0] / len(res["data"]), 3) if res["data"] else None}
            rec.update(res["report"])
            rec["elapsed_s"] = round(res["elapsed_s"], 3)
            if res.get("reencoded"):
                rec["reencoded"] = True
            if job["output"] == "-":     # stdout carries the container: the report goes to stderr
                print(_dumps(rec), file=sys.stderr, flush=True)
            else:
                _out(_dumps(rec))

    _run_jobs(_encode_job, jobs_, _worker_count(jobs), _writer(tally, (), done), "encode")
    return tally.summary(len(jobs_))


# ---------------------------------------------------------------------------
# decode
# ---------------------------------------------------------------------------


def _decode_job(job) -> dict:
    from .io.formats import detect, read_clip, write_clip
    inp = job["input"]
    data = read_bytes(inp)
    try:
        kind = detect(data)
    except GeoanimError as e:
        raise e.with_path(_name(inp))
    if job["animation"] is not None and kind not in ("gltf", "glb", "geoanim"):
        raise GeoanimError("--animation applies to glTF/GLB input only", _name(inp))
    if kind == "geoanim":
        from .decode import decode_bytes
        if isinstance(data := decode_job(job, data, _name(inp)), dict):  # every animation of a 2.0
            return data
        try:
            clip = decode_bytes(data, inp, fps=job["fps"], metric=job["metric"], force=job["force"])
        except GeoanimError as e:
            raise e.with_path(_name(inp))
    else:
        if job["metric"] is not None:
            raise GeoanimError("--metric applies to .geoanim input only", _name(inp))
        clip = read_clip(inp, fps=job["fps"], data=data, animation=job["animation"])
    try:
        blob = write_clip(clip, job["format"], base=job["base"])
    except GeoanimError as e:
        raise e.with_path(_out_name(job["output"]))
    return {"data": blob, "source_bytes": len(data), "joints": clip.joints,
            "frames": clip.frames, "fps": float(clip.fps)}


@cli.command()
@click.argument("inputs", nargs=-1, required=True, metavar="INPUT...")
@click.option("-o", "--output", required=True, metavar="OUT",
              help="Output .bvh/.gltf/.glb file, - for stdout (needs --format), or a folder.")
@click.option("--format", "fmt", type=click.Choice(["bvh", "gltf", "glb"]),
              help="Output format (default: from OUT's extension; required for - and folders).")
@click.option("--fps", type=click.FloatRange(min=0, min_open=True), metavar="F",
              help="Frame rate of the output (default: the source's).")
@click.option("--base", type=click.Path(dir_okay=False), metavar="MODEL.glb",
              help="glTF/GLB model whose meshes and skins are kept, with the animation written in.")
@click.option("--metric", callback=_metric_arg, metavar="BETA,GAMMA,SIDE",
              help="Decode every bone with this metric instead of the fitted ones (geodesic files: "
                   "1,1,left = SLERP; smooth files: the plain smooth curve, without the stored key "
                   "rates).")
@click.option("--force", is_flag=True, help="Decode even above the safety limit on output size.")
@click.option("--animation", metavar="NAME|INDEX",
              help="glTF/GLB input (converted directly): the animation to convert (default: the first).")
@click.option("-j", "--jobs", type=click.IntRange(min=1), metavar="N",
              help="Worker processes for several inputs (default: the core count).")
@_common_options
def decode(inputs, output, fmt, fps, base, metric, force, animation, jobs):
    """Decode .geoanim containers (or convert BVH/glTF) to BVH, glTF or GLB."""
    from .io.formats import output_format
    inputs, rels = batch.expand_inputs(inputs, batch.FOLDER_INPUTS["decode"], skip=output)
    folder_mode = (len(inputs) > 1 or output.endswith(("/", os.sep))
                   or (output != "-" and os.path.isdir(output)) or any(r is not None for r in rels))
    if output == "-" and not fmt:
        raise click.UsageError("-o - (stdout) needs --format bvh|gltf|glb")
    if folder_mode and not fmt:
        raise click.UsageError("an output folder needs --format bvh|gltf|glb")
    ofmt = fmt if (fmt or folder_mode) else output_format(output)
    if output == "-" and ofmt == "glb" and _stdout_is_terminal():
        raise click.UsageError("refusing to write binary GLB data to a terminal:"
                               " redirect stdout or use -o FILE")
    if base is not None and ofmt == "bvh":
        raise click.UsageError("--base applies to glTF/GLB output only")
    if base is not None and not os.path.isfile(base):
        raise GeoanimError("no such file", base)
    outs = _plan_outputs(inputs, output, ofmt, rels)
    if base is not None:
        for o in outs:
            if _same_file(base, o):
                raise GeoanimError("refusing to write the output over its own input", o)
    jobs_ = [{"input": i, "output": o, "format": ofmt, "fps": fps, "base": base,
              "metric": metric, "force": force, "animation": _animation_arg(animation),
              "subdir": r is not None}
             for i, o, r in zip(inputs, outs, rels)]
    tally = _Tally()

    def done(job, res):
        _say(f"{_name(job['input'])} -> {_out_name(job['output'])}: {res['joints']} joints, "
             f"{res['frames']} frames at {_fmt_fps(res['fps'])} fps, "
             f"{res['source_bytes']} -> {len(res['data'])} B, {res['elapsed_s']:.1f} s")

    _run_jobs(_decode_job, jobs_, _worker_count(jobs), _writer(tally, (base,), done), "decode")
    return tally.summary(len(jobs_))


# ---------------------------------------------------------------------------
# eval
# ---------------------------------------------------------------------------


def _csv_text(rows) -> str:
    import csv
    keys = []
    for r in rows:
        for k in r:
            if k not in keys:
                keys.append(k)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in keys})
    return buf.getvalue()


@cli.command("eval")
@click.argument("inputs", nargs=-1, required=True, metavar="INPUT...")
@click.option("--step", "steps", callback=_int_list, metavar="K,...",
              help="Keyframe spacings in frames to compare [default: 2,4,8].")
@click.option("--rate", "rates", callback=_float_list, metavar="R,...",
              help="Keyframe rates: fractions of the frames kept, 0 < R <= 1 (instead of --step).")
@click.option("--methods", callback=_method_list, metavar="M,...",
              help="Methods to compare: step, linear, slerp, squad, spline, geodesic, smooth,"
                   " MODE:BETA,GAMMA,SIDE (default: these, with smooth:1,1,left as the only"
                   " fixed form); also exact (source rotations, linear translations: the error of"
                   " the translations alone).")
@click.option("--translations", type=click.Choice(["own", "linear"]), default="own",
              show_default=True,
              help="Translations of each row: its method's own rule (squad, spline, step and smooth"
                   " have theirs; the others are linear), or linear for every row.")
@click.option("--objective", type=click.Choice(["rot", "pos", "hybrid"]), default="hybrid",
              show_default=True, help="Error the per-bone metric fit minimises.")
@click.option("--shell", metavar="D", callback=_amount_arg,
              help="Virtual-vertex distance: file units or P% of the skeleton height (default 2%).")
@click.option("--json", "as_json", is_flag=True, help="One JSON object per clip per line.")
@click.option("--csv", "as_csv", is_flag=True, help="CSV rows with a header line.")
@click.option("--plot", type=click.Path(dir_okay=False), metavar="FILE.png",
              help="Also draw the errors into a PNG (needs matplotlib).")
@click.option("--against", type=click.Path(dir_okay=False), metavar="X.geoanim",
              help="Also score this encoded file against the (single) input.")
@click.option("--animation", metavar="NAME|INDEX", help="glTF: the animation to evaluate.")
@click.option("--fps", type=click.FloatRange(min=0, min_open=True), metavar="F",
              help="glTF: sampling rate of the source.")
@_common_options
def eval_(inputs, steps, rates, methods, objective, translations, shell, as_json, as_csv, plot,
          against, animation, fps):
    """Compare interpolation methods on clips: a table per clip on stdout.

    With several inputs, an aggregate table follows (with --json: a last
    line {"aggregate": ...}).
    """
    if steps is not None and rates is not None:
        raise click.UsageError("give --step or --rate, not both")
    if as_json and as_csv:
        raise click.UsageError("give --json or --csv, not both")
    if against is not None and len(inputs) != 1:
        raise click.UsageError("--against compares with one input only")
    from .evaluate import methods as evaluate
    from .io.formats import read_clip
    from .progress import Progress
    if plot:                       # before any work: the tool and the target folder
        if not evaluate.have_matplotlib():
            raise GeoanimError(evaluate.PLOT_HINT)
        _check_writable_folder(os.path.dirname(os.path.abspath(plot)), plot)
    inputs = batch.expand_inputs(inputs, batch.FOLDER_INPUTS["eval"])[0]
    kw = {"objective": objective, "translations": translations}
    if steps is not None:
        kw["steps"] = steps
    if methods is not None:
        kw["methods"] = methods
    if against is not None:
        kw["against"] = against
    tally = _Tally()
    results = []
    for path in inputs:
        bar = Progress(f"eval {os.path.basename(path)}")
        try:
            clip = read_clip(path, animation=_animation_arg(animation), fps=fps)
            if shell is not None:
                kw["shell"] = batch.amount_units(shell, clip.skeleton.height())
            try:
                if rates is None:
                    result = evaluate.evaluate_clip(clip, progress=bar, **kw)
                else:  # one run per rate, rows joined
                    result = None
                    for r in rates:
                        part = evaluate.evaluate_clip(clip, rate=r, progress=bar, **kw)
                        if result is None:
                            result = part
                        else:
                            result["results"].extend(part["results"])
                            if hasattr(result, "series") and hasattr(part, "series"):
                                result.series.update(part.series)
            except GeoanimError as e:
                raise e.with_path(_name(path))
        except GeoanimError as e:
            bar.close()
            tally.error(e.with_path(_name(path)))
            continue
        except Exception as e:
            bar.close()
            tally.fail({"kind": "internal", "message": f"{type(e).__name__}: {e}",
                        "traceback": traceback.format_exc(), "where": _name(path)})
            continue
        bar.close()
        if isinstance(result, dict):
            result.setdefault("input", path)
        results.append(result)
        if as_json:
            _out(_dumps(result))
        elif not as_csv:
            if len(results) > 1:
                _out()
            _out(evaluate.format_table(result).rstrip("\n"))
    if results and as_csv:
        sys.stdout.write(_csv_text(evaluate.csv_rows(results)))
    if len(results) > 1 and not as_csv:
        agg = evaluate.aggregate(results)
        if as_json:
            _out(_dumps({"aggregate": agg}))
        else:
            _out()
            _out(evaluate.format_aggregate(agg).rstrip("\n"))
    if plot and results:
        try:
            evaluate.plot(results, plot)
        except ImportError:
            raise GeoanimError(evaluate.PLOT_HINT) from None
    return tally.summary(len(inputs))


# ---------------------------------------------------------------------------
# Entry point
# ---------------------------------------------------------------------------


def _on_signal(signum, frame):
    """SIGINT as KeyboardInterrupt; SIGTERM as :class:`~geoanim.fileio.Interrupted`, not a
    KeyboardInterrupt: CPython ends a process whose KeyboardInterrupt reached certain C-level
    code by killing itself with SIGINT, which would turn SIGTERM's status 143 into a death by
    SIGINT."""
    request_stop(signum)      # no output is committed after this, even if the exception is lost
    raise KeyboardInterrupt if signum == signal.SIGINT else Interrupted(signum)


def _pacify_stdout() -> None:
    """After a broken pipe: point stdout at /dev/null so the exit flush stays quiet."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):
        pass


def main(argv=None) -> int:
    """Entry point of the ``geoanim`` console script and ``python -m geoanim``."""
    args = list(argv) if argv is not None else sys.argv[1:]
    _State.debug = "--debug" in args
    _State.quiet = False
    clear_stop()
    set_quiet(False)
    try:
        old_term = signal.signal(signal.SIGTERM, _on_signal)
        old_int = signal.signal(signal.SIGINT, _on_signal)
    except ValueError:  # not in the main thread
        old_term = old_int = None
    try:
        rv = cli.main(args=args, prog_name="geoanim", standalone_mode=False)
        if stop_requested() is not None:    # the handler's exception was lost on the way
            raise Interrupted(stop_requested())
        return rv if isinstance(rv, int) else EXIT_OK
    except GeoanimError as e:
        print(f"geoanim: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except click.exceptions.Exit as e:
        return e.exit_code
    except click.ClickException as e:
        # usage errors: click's own message (on stderr), status 2
        e.show()
        return EXIT_BAD_INPUT
    except (click.exceptions.Abort, KeyboardInterrupt, Interrupted):
        sig = stop_requested() or signal.SIGINT
        print(f"geoanim: error: interrupted ({signal.Signals(sig).name})", file=sys.stderr)
        return 128 + int(sig)
    except BrokenPipeError:
        _pacify_stdout()
        return EXIT_INTERNAL
    except SystemExit as e:  # click's own handling of EPIPE
        if e.code == 1:
            _pacify_stdout()
        return e.code if isinstance(e.code, int) else EXIT_INTERNAL
    except MemoryError:
        print("geoanim: error: out of memory", file=sys.stderr)
        return EXIT_INTERNAL
    except Exception as e:  # internal error
        if _State.debug:
            traceback.print_exc()
        print(f"geoanim: internal error: {type(e).__name__}: {e} (run with --debug for the traceback)",
              file=sys.stderr)
        return EXIT_INTERNAL
    finally:
        _State.quiet = False
        set_quiet(False)
        if old_term is not None:
            try:
                signal.signal(signal.SIGTERM, old_term)
                signal.signal(signal.SIGINT, old_int)
            except ValueError:
                pass


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

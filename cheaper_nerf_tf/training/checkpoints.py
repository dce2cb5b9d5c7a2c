"""Checkpoints of one run directory: written whole, recorded only once readable, and
restored from the newest one that still reads.

A checkpoint `ckpt-<step>` is TensorFlow's pair of files `ckpt-<step>.index` and
`ckpt-<step>.data-00000-of-00001`. Saving writes them under a temporary prefix, reads
every tensor back, renames them into place and only then records the checkpoint in the
`checkpoint` state file (TF's text format, written to a temporary file and renamed), so a
crash or a full disk in the middle of a save leaves the previous latest checkpoint as
it was. Old checkpoints are pruned after a save has been verified, so the newest kept
checkpoint is always one that was read back whole.

On restore, a checkpoint that cannot be read (cut short, bit rot, a missing file) is
reported in one line and the next older recorded one is tried; when none reads, the run
stops with a CheckpointError (`--fresh` starts over, never implicitly).
"""

from __future__ import annotations

import glob
import os
import re
import signal
import time
from typing import Callable, Dict, Iterable, List, Optional

import tensorflow as tf

from cheaper_nerf_tf import config, errors, methods
from cheaper_nerf_tf.errors import CheckpointError, RunDirError

STATE_FILE = "checkpoint"
PREFIX = "ckpt"
_STEP = re.compile(rf"^{PREFIX}-(\d+)$")

# the checkpoint entry that holds every field variable by its path (training/run.py)
WEIGHTS = "weights"


def has_entry(path: str, name: str) -> bool:
    """Whether checkpoint `path` has an object `name` at its root (read from its object
    graph: a variable reachable along several paths is stored under only one of them)."""
    from tensorflow.core.protobuf import trackable_object_graph_pb2

    graph = trackable_object_graph_pb2.TrackableObjectGraph()
    graph.ParseFromString(tf.train.load_checkpoint(path).get_tensor("_CHECKPOINTABLE_OBJECT_GRAPH"))
    return any(child.local_name == name for child in graph.nodes[0].children)


def step_of(path: str) -> int:
    """The step number of a checkpoint path such as runs/x/checkpoints/ckpt-250."""
    m = _STEP.match(os.path.basename(path))
    return int(m.group(1)) if m else -1


def read_back(path: str) -> None:
    """Read every tensor of checkpoint `path`; raise whatever the reader raises.

    TensorFlow reports a damaged checkpoint through several error types (OpError,
    DataLossError, NotFoundError, IndexError for a short data file), so callers catch
    Exception and report its first line.
    """
    reader = tf.train.load_checkpoint(path)
    for key in reader.get_variable_to_shape_map():
        reader.get_tensor(key)


def first_line(e: BaseException) -> str:
    """'<type>: <first line>': TF's reader errors need their type to make sense."""
    return f"{type(e).__name__}: {errors.first_line(e)}"


def settings_mismatch(saved: Dict, current: Dict) -> List[str]:
    """The settings deciding a checkpoint's variables (config.setting's `shapes`) in which
    config dicts `saved` and `current` differ, as '--name=saved (now current)' strings. A
    resumed run must match the run that wrote the checkpoint in each; the rest (learning
    rate, step count, ...) may change between runs."""
    def get(d, section, name):
        value = d.get(section, {}).get(name)
        return tuple(value) if isinstance(value, list) else value

    def fine_size(d, name):  # 0: the coarse network's size
        return get(d, "model", name) or get(d, "model", name[:-len("_fine")])

    both = (methods.fold_record(saved), current)  # a record in an older layout too
    has_fine = all((get(d, "render", "n_importance") or 0) > 0 for d in both)
    groups = set().union(*(methods.shape_groups(get(d, "render", "method")) for d in both))
    out = []
    for section, f in config.settings():
        rule, name = f.metadata["shapes"], f.name
        if not rule or (rule == "fine" and not has_fine) or (
                rule in config.SHAPE_GROUPS and rule not in groups):
            continue
        a, b = (fine_size(d, name) if rule == "fine" else get(d, section, name) for d in both)
        if rule == "presence":  # what matters is whether the stage exists
            a, b = bool(a), bool(b)
            if a != b:
                out.append(f"--{name} {'> 0' if a else '= 0'} (now {'> 0' if b else '= 0'})")
            continue
        if rule == "loss_scale" and "mixed_float16" not in (a, b):
            continue  # only float16's loss scale adds variables
        if a is not None and b is not None and a != b:
            out.append(f"--{name}={_fmt(a)} (now {_fmt(b)})")
    return out


def _fmt(v) -> str:
    return ",".join(str(x) for x in v) if isinstance(v, tuple) else str(v)


class CheckpointStore:
    """Save, verify, prune and restore the checkpoints of `checkpoint` in `directory`.

    Args:
      checkpoint: the tf.train.Checkpoint of the run's objects.
      directory: the checkpoints folder (created on the first save).
      keep: how many recorded checkpoints to keep (at least 1).
      log: where one-line notices go.
    """

    def __init__(self, checkpoint: tf.train.Checkpoint, directory: str, keep: int,
                 log: Callable[[str], None] = print,
                 legacy: Optional[Callable[[], tf.train.Checkpoint]] = None):
        self.checkpoint = checkpoint
        # how to read a checkpoint written before the fields' weights had their own entry
        # (no WEIGHTS entry): they were saved only through the optimizer that holds them
        self.legacy = legacy
        # created now so that write() saves it too: a checkpoint then restores with every
        # object matched, as one written by CheckpointManager does
        checkpoint.save_counter  # noqa: B018
        self.directory = directory
        self.keep = max(1, int(keep))
        self.log = log
        self._verified: set = set()  # prefixes read back whole in this process
        self._restored_step: Optional[int] = None

    # --- the state file ------------------------------------------------------------------
    def recorded(self) -> List[str]:
        """Recorded checkpoint prefixes, newest first.

        From the state file; when that is missing or unreadable, from the index files
        present (a damaged state file must not hide good checkpoints).
        """
        state_path = os.path.join(self.directory, STATE_FILE)
        paths: Optional[List[str]] = None
        if os.path.exists(state_path):
            try:
                state = tf.train.get_checkpoint_state(self.directory)
                if state is not None:
                    names = list(state.all_model_checkpoint_paths) or [
                        state.model_checkpoint_path]
                    paths = [os.path.join(self.directory, os.path.basename(p))
                             for p in names if p]
            except Exception as e:  # a cut-short or garbled text proto
                self.log(f"checkpoint state file {state_path} cannot be read "
                         f"({first_line(e)}): looking at the checkpoint files instead")
        if not paths:
            paths = [p[:-len(".index")] for p in
                     glob.glob(os.path.join(self.directory, f"{PREFIX}-*.index"))]
        paths = [p for p in paths if step_of(p) >= 0]
        return sorted(set(paths), key=step_of, reverse=True)

    @property
    def latest(self) -> Optional[str]:
        rec = self.recorded()
        return rec[0] if rec else None

    def _write_state(self, paths: List[str]) -> None:
        """Record paths (newest first) in TF's text format, atomically."""
        names = [os.path.basename(p) for p in sorted(paths, key=step_of)]
        now = time.time()
        lines = [f'model_checkpoint_path: "{names[-1]}"']
        lines += [f'all_model_checkpoint_paths: "{n}"' for n in names]
        lines += [f"all_model_checkpoint_timestamps: {now}" for _ in names]
        lines.append(f"last_preserved_timestamp: {now}")
        tmp = os.path.join(self.directory, f".{STATE_FILE}.tmp-{os.getpid()}")
        with open(tmp, "w") as f:
            f.write("\n".join(lines) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, os.path.join(self.directory, STATE_FILE))

    # --- saving --------------------------------------------------------------------------
    def save(self, step: int) -> str:
        """Write ckpt-<step>, read it back, record it as the latest, prune old ones.

        Raises RunDirError (one line, the previous checkpoint untouched) when the folder
        cannot be written or the written files do not read back.
        """
        final = os.path.join(self.directory, f"{PREFIX}-{step}")
        recorded = self.recorded()
        previous = recorded[0] if recorded else None
        if final in self._verified and previous == final:
            return final  # already saved at this step in this process
        keep_msg = (f"the previous checkpoint {previous} is kept" if previous
                    else "no checkpoint was kept")
        tmp = os.path.join(self.directory, f".tmp-{PREFIX}-{step}-{os.getpid()}")
        try:
            os.makedirs(self.directory, exist_ok=True)
            written = self.checkpoint.write(tmp)
        except Exception as e:
            _remove(_files_of(tmp))
            raise RunDirError(f"cannot write checkpoint {final} ({first_line(e)}); "
                              f"{keep_msg}: free disk space or choose another --run_dir, "
                              "then run the same command to resume") from None
        try:
            read_back(written)
        except Exception as e:
            _remove(_files_of(tmp))
            raise RunDirError(f"checkpoint {final} did not read back after writing "
                              f"({first_line(e)}): the disk may be full or failing; "
                              f"{keep_msg}") from None
        try:
            # the data file first: an index without its data reads as damaged, never as
            # a checkpoint of other weights
            for src in sorted(_files_of(tmp), key=lambda p: p.endswith(".index")):
                os.replace(src, final + src[len(tmp):])
            kept = [final] + [p for p in recorded if p != final]
            kept = sorted(kept, key=step_of, reverse=True)[:self.keep]
            self._write_state(kept)
        except OSError as e:
            raise RunDirError(f"cannot record checkpoint {final} ({e.strerror or e}); "
                              f"{keep_msg}") from None
        self._verified.add(final)
        self._prune(set(kept))
        return final

    def _prune(self, kept: Iterable[str]) -> None:
        kept = set(kept)
        for index in glob.glob(os.path.join(self.directory, f"{PREFIX}-*.index")):
            prefix = index[:-len(".index")]
            if prefix not in kept and step_of(prefix) >= 0:
                _remove(_files_of(prefix))

    # --- restoring -----------------------------------------------------------------------
    def restore(self) -> Optional[str]:
        """Restore the newest readable recorded checkpoint; None when there is none.

        A damaged one is reported in one line and skipped; when every recorded
        checkpoint is damaged, CheckpointError says so (nothing is deleted).
        """
        candidates = self.recorded()
        failures = []
        for path in candidates:
            try:
                read_back(path)
            except Exception as e:
                failures.append(f"{os.path.basename(path)}: {first_line(e)}")
                older = candidates[len(failures)] if len(failures) < len(candidates) else None
                self.log(f"checkpoint {path} cannot be read ({first_line(e)}): "
                         + (f"using the older {os.path.basename(older)}" if older
                            else "no older checkpoint is left"))
                continue
            # every object of ours must be matched; a checkpoint may hold more (the
            # optimizer of a run that load_run restores without one)
            checkpoint = self.checkpoint
            if self.legacy is not None and not has_entry(path, WEIGHTS):
                checkpoint = self.legacy()
            checkpoint.restore(path).assert_existing_objects_matched().expect_partial()
            self._verified.add(path)
            return path
        if failures:
            raise CheckpointError(
                f"no readable checkpoint in {self.directory} ({'; '.join(failures)}): "
                "pass --fresh to start this run over (the damaged files are moved aside), "
                "or --run_dir=<another folder>")
        return None

    def move_aside(self) -> Optional[str]:
        """Move the checkpoints folder to checkpoints.replaced-<time> (for --fresh);
        returns the new path, or None when there was nothing to move."""
        if not os.path.isdir(self.directory) or not os.listdir(self.directory):
            return None
        dest = f"{self.directory}.replaced-{time.strftime('%Y%m%d-%H%M%S')}"
        os.replace(self.directory, dest)
        self._verified.clear()
        return dest


def _files_of(prefix: str) -> List[str]:
    return glob.glob(glob.escape(prefix) + ".index") + glob.glob(
        glob.escape(prefix) + ".data-*")


def _remove(paths: Iterable[str]) -> None:
    for p in paths:
        try:
            os.remove(p)
        except OSError:
            pass


class SaveOnInterrupt:
    """Ctrl-C or SIGTERM inside the block saves a checkpoint before the run stops.

    SIGTERM is turned into KeyboardInterrupt while the block runs (in the main thread);
    on the way out, save() is called and where it wrote is logged.
    """

    def __init__(self, save: Callable[[], Optional[str]], step: Callable[[], int],
                 log: Callable[[str], None]):
        self.save, self.step, self.log = save, step, log
        self.previous = None

    def __enter__(self):
        def on_term(signum, frame):
            raise KeyboardInterrupt
        try:
            self.previous = signal.signal(signal.SIGTERM, on_term)
        except ValueError:  # not the main thread
            self.previous = None
        return self

    def __exit__(self, exc_type, exc, tb):
        if self.previous is not None:
            signal.signal(signal.SIGTERM, self.previous)
        if exc_type is KeyboardInterrupt:
            path = self.save()
            self.log(f"interrupted at step {self.step()}; saved {path}; run the same command "
                     "again to resume")
        return False

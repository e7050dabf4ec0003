"""The package's command lines: absl flags, and one way to fail on a bad one.

Each entry point (``vdp_jax.evaluate``, ``vdp_jax.collect``, ``vdp_jax.convert``) defines its flags
in ``define_flags(flag_values)``, so importing it defines nothing, and runs on the parsed values in
``run(args)``:

    def main(argv=None):  # in-process (tests, scripts): a fresh flag set per call
      return run(cli.parse(define_flags, argv, prog=PROG, doc=__doc__))

    if __name__ == "__main__":  # absl.app.run, the flags on absl's FLAGS beside absl's own
      cli.run_app(define_flags, run, prog=PROG, doc=__doc__)

``vdp_jax.train`` (an ml_collections config file among its flags) parses absl's FLAGS with
``parse_or_exit``. Either way ``--flag=value`` and ``--flag value`` both work, booleans are
``--flag`` / ``--noflag``, ``--help`` prints the module's docstring and its flags and exits 0, and
a bad command line (unknown flag, bad value, missing required flag, unexpected argument) prints
one line naming it and exits 2 before any work starts.

Errors the user can act on arrive the same way, as one line naming the file and what to do, with no
traceback: a config file that is missing or fails to load (``parse_or_exit``'s ``config_flags``),
exit 2; a full disk while the command runs (``exit_on_disk_full``, around every ``run_app``
command), exit 1. ``VDP_DEBUG=1`` in the environment turns those lines back into the exceptions
with their tracebacks (``fail``'s ``error``).
"""

from __future__ import annotations

import contextlib
import errno
import io
import logging
import os
import re
import sys
import threading
import types
from typing import Any, Callable, Iterator, NoReturn, Sequence

from absl import flags

HELP_ARGS = frozenset({"-h", "-?", "-help", "--help", "-helpshort", "--helpshort", "-helpfull", "--helpfull"})

# What mujoco.mjx prints (print, not logging) on import when its optional Warp backend is not
# installed; the package's MJX code runs the JAX implementation, which does not need Warp.
MISSING_WARP_LINES = frozenset(
  {
    "Failed to import warp: No module named 'warp'",
    "Failed to import mujoco_warp: No module named 'warp'",
  }
)


DEBUG_ENV = "VDP_DEBUG"

# errno values of a disk with no room left for the command's output.
DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})
# The flags naming where an entry point writes, for a full disk's message (run_app).
OUTPUT_FLAGS = ("out", "dst", "workdir")
# The same faults as the text of errors that carry no errno (tensorstore's, orbax's wrappers).
DISK_FULL_TEXTS = ("No space left on device", "Disk quota exceeded", "OS error 28")


def usage_error(prog: str, message: str) -> NoReturn:
  """Prints ``<prog>: bad command line: <message>`` to stderr and exits with status 2."""
  print(f"{prog}: bad command line: {message}", file=sys.stderr)
  sys.exit(2)


def debugging() -> bool:
  """Whether ``VDP_DEBUG`` is set (to anything but empty or 0): errors ``fail`` would report in
  one line are raised instead, with their tracebacks."""
  return os.environ.get(DEBUG_ENV, "").strip() not in ("", "0")


def fail(prog: str, message: str, status: int = 2, error: BaseException | None = None) -> NoReturn:
  """Prints ``<prog>: <message>`` to stderr as one line and exits with ``status``: 2 when the input
  (a file, a flag) is wrong, 1 for a fault while running. Under ``VDP_DEBUG`` the exception being
  reported, ``error``, is raised instead, so its traceback shows."""
  if error is not None and debugging():
    raise error
  print(f"{prog}: {_flatten(message)}", file=sys.stderr)
  sys.exit(status)


def disk_full(err: BaseException) -> BaseException | None:
  """The exception in ``err``'s chain (causes, contexts, exception groups) reporting a full disk
  (errno ENOSPC / EDQUOT, or that text where a library wrapped it); None if there is none."""
  seen: set[int] = set()
  todo: list[BaseException | None] = [err]
  while todo:
    e = todo.pop()
    if e is None or id(e) in seen:
      continue
    seen.add(id(e))
    if isinstance(e, OSError) and e.errno in DISK_FULL_ERRNOS:
      return e
    if any(text in str(e) for text in DISK_FULL_TEXTS):
      return e
    todo += [e.__cause__, e.__context__, *getattr(e, "exceptions", ())]
  return None


def _disk_full_text(full: BaseException) -> str:
  """``<reason> writing <file>`` for a disk-full error, the file taken from the OSError or, for
  tensorstore's errors (orbax's array writes), from the first quoted path in the text."""
  reason = getattr(full, "strerror", None) or "No space left on device"
  filename = getattr(full, "filename", None)
  if not filename:
    quoted = re.search(r'file "([^"]+)"', str(full))
    filename = quoted.group(1) if quoted else None
  if filename:
    return f"{reason} writing {filename}"
  if isinstance(full, OSError) and full.strerror:
    return full.strerror
  text = _flatten(str(full))
  return text if len(text) <= 300 else text[:300] + "..."


class _HoldBackDiskFull(logging.Filter):
  """Holds back log records whose exception is a full disk (orbax's background save threads log
  one traceback per thread) and remembers the first; the command reports the fault once."""

  def __init__(self):
    super().__init__()
    self.held: BaseException | None = None

  def filter(self, record: logging.LogRecord) -> bool:
    error = record.exc_info[1] if record.exc_info else None
    full = disk_full(error) if error is not None else None
    if full is None:
      return True
    self.held = self.held or full
    return False


@contextlib.contextmanager
def exit_on_disk_full(prog: str, where: str | None = None, advice: str = "") -> Iterator[None]:
  """Turns a full disk inside the block into one line and exit status 1: the file being written,
  the directory ``where`` the command writes and ``advice`` on what to do besides freeing space.

  Meanwhile the tracebacks of the same fault in background threads (logged, or raised out of a
  thread) are held back; if the block ends without the fault reaching it, one warning line says
  that a background write failed. Any other exception passes through unchanged. Under
  ``VDP_DEBUG`` nothing is held back."""
  hold = _HoldBackDiskFull()
  handlers = [] if debugging() else list(logging.getLogger().handlers)
  for handler in handlers:
    handler.addFilter(hold)
  thread_hook = threading.excepthook

  def quiet_thread_hook(hook_args):
    full = disk_full(hook_args.exc_value) if hook_args.exc_value is not None else None
    if full is None:
      thread_hook(hook_args)
    else:
      hold.held = hold.held or full

  if not debugging():
    threading.excepthook = quiet_thread_hook
  try:
    yield
  except Exception as err:  # pylint: disable=broad-except
    full = disk_full(err)
    if full is None:
      raise
    place = f"the disk holding {where} is full" if where else "the disk is full"
    advice = f"; {advice}" if advice else ""
    message = f"{place} ({_disk_full_text(full)}): free space on it or write elsewhere{advice}"
    fail(prog, f"{message} ({DEBUG_ENV}=1 shows the traceback)", 1, error=err)
  finally:
    threading.excepthook = thread_hook
    for handler in handlers:
      handler.removeFilter(hold)
  if hold.held is not None:
    print(
      f"{prog}: warning: a background write failed, the disk is full ({_disk_full_text(hold.held)}); "
      "the output may be incomplete",
      file=sys.stderr,
    )


def _flatten(message: str) -> str:
  return " ".join(message.replace("\\n", " ").replace("\\'", "'").split())


def _one_line(err: Exception) -> str:
  message = str(err)
  if isinstance(err, (AttributeError, KeyError)) and len(message) > 1 and message[0] == message[-1] == "'":
    message = "unknown config field " + message[1:-1]  # ConfigDict's repr-quoted "did you mean" text
  return _flatten(message)


# What ml_collections puts before the traceback of a TypeError / ValueError raised in a config file.
_CONFIG_TRACE = "Error whilst parsing config file:"
_USAGE_ERRORS = (AttributeError, KeyError, TypeError, ValueError, flags.Error)


def _argv_value(argv: Sequence[str], name: str) -> str | None:
  """The last value ``argv`` gives flag ``name`` (``--name=V`` or ``--name V``, one dash or two)."""
  value = None
  for i, arg in enumerate(argv):
    if arg == "--":
      break
    for dash in ("--", "-"):
      if arg.startswith(f"{dash}{name}="):
        value = arg[len(dash) + len(name) + 1 :]
      elif arg == f"{dash}{name}" and i + 1 < len(argv):
        value = argv[i + 1]
  return value


def _config_file_error(name: str, spec: str, err: BaseException) -> str | None:
  """The one line for flag ``name``'s config file ``spec`` (``FILE.py[:ARG]``) that failed to load
  with ``err``; None when ``err`` is not about loading the file (an override's typo, say)."""
  path = spec.split(":", 1)[0]
  where = f"--{name} {path}"
  if not os.path.isfile(path):
    relative = "" if os.path.isabs(path) else f" (a relative path is looked up from {os.getcwd()})"
    return (
      f"{where}: no such config file{relative}; pass a config file's path, e.g. configs/mjx.py:poke_cube "
      "from the checkout or that file's absolute path from anywhere"
    )
  debug = f"{DEBUG_ENV}=1 shows the traceback"
  if _CONFIG_TRACE in str(err):
    last = [line for line in str(err).splitlines() if line.strip()][-1].strip()  # "ValueError: ..."
    return f"{where}: get_config({spec.split(':', 1)[1] if ':' in spec else ''}) failed: {last} ({debug})"
  if isinstance(err, ImportError):
    return (
      f"{where}: the config file imports a module Python cannot find ({err}); import the package's "
      "settings from vdp_jax (e.g. vdp_jax.presets), or put the module's directory on PYTHONPATH "
      f"({debug})"
    )
  if isinstance(err, _USAGE_ERRORS):
    return None
  return f"{where}: the config file failed to load: {type(err).__name__}: {err} ({debug})"


def _print_help(doc: str | None, define: Callable[[flags.FlagValues], Any] | None, flag_values) -> None:
  shown = flag_values
  if define is not None:  # only the entry point's own flags, not absl's or other libraries'
    shown = flags.FlagValues()
    define(shown)
  if doc:
    print(doc.strip() + "\n")
  print("flags:\n" + shown.get_help(prefix="  ", include_special_flags=False))


def parse_or_exit(
  flag_values: flags.FlagValues,
  argv: Sequence[str],
  *,
  prog: str,
  doc: str | None = None,
  define: Callable[[flags.FlagValues], Any] | None = None,
  config_flags: Sequence[str] = (),
) -> list[str]:
  """Parses ``argv`` (``argv[0]`` the program) into ``flag_values``; returns the positional
  arguments after ``argv[0]``.

  ``--help`` (or ``-h``, ``--helpfull``) prints ``doc`` and the flags ``define`` adds to a fresh
  flag set (default: all of ``flag_values``) and exits 0. A bad command line (a ConfigDict
  override's unknown field or wrong type included) exits 2 through ``usage_error``. So does a
  config file named by one of ``config_flags`` (ml_collections ``DEFINE_config_file`` flags) that
  is missing, does not import or whose ``get_config`` raises: one line naming the file.
  """
  argv = list(argv)
  options = argv[1 : argv.index("--")] if "--" in argv else argv[1:]
  if HELP_ARGS.intersection(options):
    _print_help(doc, define, flag_values)
    sys.exit(0)
  try:
    rest = flag_values(argv)[1:]
  except Exception as err:  # pylint: disable=broad-except
    for name in config_flags:
      spec = _argv_value(options, name)
      message = spec and _config_file_error(name, spec, err)
      if message:
        fail(prog, message, 2, error=err)
    if isinstance(err, _USAGE_ERRORS):
      usage_error(prog, _one_line(err))
    raise
  for name in config_flags:
    try:
      # ml_collections defers an OSError while loading the file (a missing one) until the config
      # is first read, which would be deep inside the command.
      getattr(flag_values[name].value, "lock", None)
    except OSError as err:
      spec = flag_values[name].config_filename
      message = _config_file_error(name, spec, err.__cause__ or err) or f"--{name} {spec}: {err}"
      fail(prog, message, 2, error=err)
  return rest


def parse(
  define: Callable[[flags.FlagValues], Any],
  argv: Sequence[str] | None = None,
  *,
  prog: str,
  doc: str | None = None,
  positionals: Sequence[str] = (),
  flag_values: flags.FlagValues | None = None,
) -> types.SimpleNamespace:
  """The values of the flags ``define`` adds, parsed from ``argv`` (without the program name;
  default ``sys.argv[1:]``), as attributes, and the positional arguments named ``positionals``.

  The flags go on a fresh ``FlagValues`` unless ``flag_values`` is given, so in-process callers
  can parse again and again in one process. A missing or extra positional argument exits 2.
  """
  flag_values = flags.FlagValues() if flag_values is None else flag_values
  before = set(flag_values)
  define(flag_values)
  names = [name for name in flag_values if name not in before]
  argv = sys.argv[1:] if argv is None else list(argv)
  rest = parse_or_exit(flag_values, [prog, *argv], prog=prog, doc=doc, define=define)
  if len(rest) > len(positionals):
    usage_error(prog, f"unexpected argument(s) {' '.join(rest[len(positionals) :])}")
  if len(rest) < len(positionals):
    usage_error(prog, f"missing the <{positionals[len(rest)]}> argument")
  values = {name: flag_values[name].value for name in names}
  return types.SimpleNamespace(**values, **dict(zip(positionals, rest)))


def run_app(
  define: Callable[[flags.FlagValues], Any],
  run: Callable[[types.SimpleNamespace], Any],
  *,
  prog: str,
  doc: str | None = None,
  positionals: Sequence[str] = (),
) -> NoReturn:
  """``python -m`` entry: defines the flags on absl's FLAGS (where absl's own, ``--verbosity`` or
  ``--flagfile``, also parse), parses ``sys.argv`` once and runs ``run(args)`` under
  ``absl.app.run``, logging at WARNING unless ``--verbosity`` says otherwise. ``run``'s result is
  the exit status when it is an int, else 0. A full disk ends it through ``exit_on_disk_full``,
  naming the command's output directory: the first of its ``--out``, ``--dst`` or ``--workdir``
  flags that is set. Compilations go through JAX's persistent cache when ``JAX_COMPILATION_CACHE_DIR``
  is set, with one line at the end saying what it reused (``compilation_cache``)."""
  from absl import app  # pylint: disable=import-outside-toplevel
  from absl import logging as absl_logging  # pylint: disable=import-outside-toplevel

  args = parse(define, sys.argv[1:], prog=prog, doc=doc, positionals=positionals, flag_values=flags.FLAGS)

  def main(_):
    if not flags.FLAGS["verbosity"].present:
      # Warnings and errors only, as without absl's log handler: INFO from libraries (orbax, MJX's
      # device notice) would bury the command's own output; --verbosity=0 brings it back.
      absl_logging.set_verbosity(absl_logging.WARNING)
    output = next((getattr(args, n) for n in OUTPUT_FLAGS if getattr(args, n, None)), None)
    from vdp_jax.paths import as_path  # pylint: disable=import-outside-toplevel

    with exit_on_disk_full(prog, where=output and os.fspath(as_path(output))), compilation_cache(prog):
      status = run(args)
    return status if isinstance(status, int) else 0

  app.run(main, flags_parser=lambda argv: argv)  # already parsed above


# jax.monitoring events of the persistent compilation cache, counted by compilation_cache.
_CACHE_EVENTS = {
  "/jax/compilation_cache/cache_hits": "loaded",
  "/jax/compilation_cache/cache_misses": "added",
}
_CACHE_SAVED_EVENT = "/jax/compilation_cache/compile_time_saved_sec"
_cache_counts: dict[str, float] = {"loaded": 0, "added": 0, "saved_s": 0.0}
_cache_listening = False


def _count_cache_event(event: str, **_) -> None:
  if event in _CACHE_EVENTS:
    _cache_counts[_CACHE_EVENTS[event]] += 1


def _count_cache_seconds(event: str, seconds: float, **_) -> None:
  if event == _CACHE_SAVED_EVENT:
    _cache_counts["saved_s"] += seconds


@contextlib.contextmanager
def compilation_cache(prog: str) -> Iterator[None]:
  """Reports JAX's persistent compilation cache over the block: when ``JAX_COMPILATION_CACHE_DIR``
  names a directory (JAX reads the variable itself), every program that takes at least
  ``jax_persistent_cache_min_compile_time_secs`` (1 s) to compile is written there, and a later run
  compiling the same program on the same JAX version and device loads it instead. On leaving the
  block one line says how many programs came from the cache (and the compile time that saved) and
  how many were compiled and added. Without the variable it says nothing and changes nothing."""
  global _cache_listening  # pylint: disable=global-statement
  import jax  # pylint: disable=import-outside-toplevel

  directory = jax.config.jax_compilation_cache_dir
  if not directory:
    yield
    return
  os.makedirs(directory, exist_ok=True)
  if not _cache_listening:  # jax.monitoring has no public way to remove a listener: register once
    jax.monitoring.register_event_listener(_count_cache_event)
    jax.monitoring.register_event_duration_secs_listener(_count_cache_seconds)
    _cache_listening = True
  before = dict(_cache_counts)
  try:
    yield
  finally:
    loaded = int(_cache_counts["loaded"] - before["loaded"])
    added = int(_cache_counts["added"] - before["added"])
    saved = max(0.0, _cache_counts["saved_s"] - before["saved_s"])  # retrieval can outlast a tiny compile
    print(
      f"{prog}: compilation cache {directory}: {loaded} program(s) loaded from it"
      + (f" (saving about {saved:.0f}s of compiling)" if loaded else "")
      + f", {added} compiled and added",
      flush=True,
    )


@contextlib.contextmanager
def quiet_missing_warp() -> Iterator[None]:
  """Holds back ``MISSING_WARP_LINES`` printed inside the block (the first import of
  ``mujoco.mjx``): a notice about an optional backend the package does not use, printed on every
  command. Any other line printed meanwhile still comes out, after the block, and a Warp that is
  installed but fails to load is still reported."""
  captured = io.StringIO()
  try:
    with contextlib.redirect_stdout(captured):
      yield
  finally:
    for line in captured.getvalue().splitlines(keepends=True):
      if line.rstrip("\n") not in MISSING_WARP_LINES:
        sys.stdout.write(line)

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
"""

from __future__ import annotations

import contextlib
import io
import sys
import types
from typing import Any, Callable, Iterator, NoReturn, Sequence

from absl import flags

HELP_ARGS = frozenset(
  {"-h", "-?", "-help", "--help", "-helpshort", "--helpshort", "-helpfull", "--helpfull"}
)

# What mujoco.mjx prints (print, not logging) on import when its optional Warp backend is not
# installed; the package's MJX code runs the JAX implementation, which does not need Warp.
MISSING_WARP_LINES = frozenset(
  {
    "Failed to import warp: No module named 'warp'",
    "Failed to import mujoco_warp: No module named 'warp'",
  }
)


def usage_error(prog: str, message: str) -> NoReturn:
  """Prints ``<prog>: bad command line: <message>`` to stderr and exits with status 2."""
  print(f"{prog}: bad command line: {message}", file=sys.stderr)
  sys.exit(2)


def _one_line(err: Exception) -> str:
  message = str(err)
  if isinstance(err, (AttributeError, KeyError)) and len(message) > 1 and message[0] == message[-1] == "'":
    message = "unknown config field " + message[1:-1]  # ConfigDict's repr-quoted "did you mean" text
  return message.replace("\\n", " ").replace("\n", " ").replace("\\'", "'")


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
) -> list[str]:
  """Parses ``argv`` (``argv[0]`` the program) into ``flag_values``; returns the positional
  arguments after ``argv[0]``.

  ``--help`` (or ``-h``, ``--helpfull``) prints ``doc`` and the flags ``define`` adds to a fresh
  flag set (default: all of ``flag_values``) and exits 0. A bad command line (a ConfigDict
  override's unknown field or wrong type included) exits 2 through ``usage_error``.
  """
  argv = list(argv)
  options = argv[1 : argv.index("--")] if "--" in argv else argv[1:]
  if HELP_ARGS.intersection(options):
    _print_help(doc, define, flag_values)
    sys.exit(0)
  try:
    return flag_values(argv)[1:]
  except (AttributeError, KeyError, TypeError, ValueError, flags.Error) as err:
    usage_error(prog, _one_line(err))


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
  the exit status when it is an int, else 0."""
  from absl import app  # pylint: disable=import-outside-toplevel
  from absl import logging as absl_logging  # pylint: disable=import-outside-toplevel

  args = parse(define, sys.argv[1:], prog=prog, doc=doc, positionals=positionals, flag_values=flags.FLAGS)

  def main(_):
    if not flags.FLAGS["verbosity"].present:
      # Warnings and errors only, as without absl's log handler: INFO from libraries (orbax, MJX's
      # device notice) would bury the command's own output; --verbosity=0 brings it back.
      absl_logging.set_verbosity(absl_logging.WARNING)
    status = run(args)
    return status if isinstance(status, int) else 0

  app.run(main, flags_parser=lambda argv: argv)  # already parsed above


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

"""tyro's parse for our command lines (train.py and reproduce): `--help` laid out for the
terminal, and an error box turned into one line.

tyro is imported inside the functions, so importing this module loads nothing (a command puts
its signal handler in place first).
"""

import contextlib
import inspect
import io
import os
import re
import shutil
import sys
import textwrap


def _box_line(box: str) -> str:
    """The message of a tyro error box as one line: what stands between its first rule (the
    top border, or the line under the title where tyro draws in ASCII) and the next; the
    field path tyro puts before our own checks' messages ("Error parsing exp.run: ") left out, and
    before an option's ("Error parsing --seed: ") its "Error parsing"."""
    words, inside = [], False
    for row in box.splitlines():
        row = row.strip().strip("│|").strip()
        if row.startswith(("╭", "╰", "+")) or (row and set(row) <= {"─", "-"}):
            if inside:
                break
            inside = True
        elif inside and row:
            words.append(row)
    line = re.sub(r"^Error parsing [\w.]+: ", "", " ".join(" ".join(words).split()))
    return re.sub(r"^Error parsing (--[\w.-]+): ", r"\1: ", line)


@contextlib.contextmanager
def _wide_columns():
    """A terminal width no message wraps at (tyro lays its boxes out to it)."""
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "10000"
    try:
        yield
    finally:
        if old is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = old


def paragraphs(text: str) -> list[str]:
    """`text`'s paragraphs (split at blank lines), each one line, its indentation gone; a
    paragraph whose lines are all indented (example commands) kept line by line."""
    out = []
    for block in re.split(r"\n\s*\n", inspect.cleandoc(text)):
        lines = block.splitlines()
        indented = all(line.startswith(" ") for line in lines)
        out.append("\n".join(lines) if indented else " ".join(" ".join(lines).split()))
    return out


def filled(doc: str, width: int) -> str:
    """`doc`'s paragraphs filled to `width` columns, the indented ones as they are."""
    return "\n\n".join(p if p.startswith(" ") else textwrap.fill(p, width, break_on_hyphens=False)
                       for p in paragraphs(doc))


@contextlib.contextmanager
def _reflowed_help(description: str):
    """tyro keeps a docstring's line breaks wherever the next line starts with a non-letter, and an
    indented continuation line always does: the boxes then break mid-sentence. For this parse
    each help text is its paragraphs instead (tyro wraps them to the box), the description
    as filled (tyro prints a description as given)."""
    from tyro import _strings

    keep = _strings.remove_single_line_breaks
    _strings.remove_single_line_breaks = lambda text: (
        description if text == description else "\n\n".join(paragraphs(text)))
    try:
        yield
    finally:
        _strings.remove_single_line_breaks = keep


# tyro's words for a value that is not of its option's type: (pattern, what ours say it needs).
_NOT_OF_TYPE = (
    (r"(--[\w.-]+): no type matching \{None\}\|INT could be instantiated from \['(.*?)'\].*",
     "an integer (or None)"),
    (r"(--[\w.-]+): no type matching \{None\}\|FLOAT could be instantiated from \['(.*?)'\].*",
     "a number (or None)"),
    (r"(--[\w.-]+): invalid literal for int\(\) with base 10: '(.*?)'$", "an integer"),
    (r"(--[\w.-]+): could not convert string to float: '(.*?)'$", "a number"),
)


def _not_of_type(line: str) -> tuple[str, str, str] | None:
    """(flag, value, what it needs) where tyro's error `line` says a value is not of its type."""
    for pattern, needs in _NOT_OF_TYPE:
        m = re.match(pattern, line)
        if m:
            return m[1], m[2], needs
    return None


def _whole(value: str) -> str | None:
    """`value` as an integer's digits where it is a number with no fraction (1e5, 2.0e6, 300.0)."""
    try:
        number = float(value)
    except ValueError:
        return None
    return str(int(number)) if number.is_integer() and abs(number) < 2**63 else None


def parse(cls, argv, *, description: str, **kwargs):
    """`tyro.cli(cls, args=argv, ...)`: `--help` (on stdout) with `description` and every help
    text as paragraphs; an error box (an unknown option, a bad value, a check that raised while
    tyro built the config) as a one-line ValueError. An integer option given a whole number in
    another form (`--total-steps 1e5`) takes it."""
    argv = list(argv)
    while True:
        try:
            return _parse(cls, argv, description=description, **kwargs)
        except ValueError as err:
            bad = _not_of_type(str(err))
            if bad is None:
                raise
            flag, value, needs = bad
            at = [i for i, a in enumerate(argv[:-1]) if a == flag and argv[i + 1] == value]
            if needs.startswith("an integer") and _whole(value) is not None and at:
                argv[at[-1] + 1] = _whole(value)
                continue
            raise ValueError(f"{flag}: {needs}, got {value}") from None


def _parse(cls, argv, *, description: str, **kwargs):
    import tyro

    kwargs = {"args": list(argv), "config": (tyro.conf.AvoidSubcommands,), **kwargs}
    if "-h" in argv or "--help" in argv:
        description = filled(description, min(shutil.get_terminal_size((80, 24)).columns, 100))
        with _reflowed_help(description):
            return tyro.cli(cls, description=description, **kwargs)
    captured = io.StringIO()
    try:
        with _wide_columns(), contextlib.redirect_stderr(captured):
            return tyro.cli(cls, description=description, **kwargs)
    except SystemExit as exit_:
        if exit_.code in (0, None):
            raise
        line = _box_line(captured.getvalue())
        if not line:
            sys.stderr.write(captured.getvalue())
            raise
        raise ValueError(line) from None
    finally:
        if captured.getvalue() and sys.exc_info()[0] is None:
            sys.stderr.write(captured.getvalue())  # a warning of a parse that went through

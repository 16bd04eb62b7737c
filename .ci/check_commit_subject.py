"""Commit subjects of at most 72 characters, the detail in the body (issue 14).

As a pre-commit ``commit-msg`` hook: ``check_commit_subject.py .git/COMMIT_EDITMSG``. In
``.ci/run``: ``check_commit_subject.py --since REV`` checks every commit after ``REV`` (the
commit that introduced the rule; older subjects are history). Exit 1 with one line per subject
that is too long.
"""

from __future__ import annotations

import subprocess
import sys

MAX_SUBJECT = 72


def _subject_problems(subjects: list[tuple[str, str]]) -> list[str]:
    return [
        f"{where}: subject of {len(s)} characters; allowed at most {MAX_SUBJECT}: {s[:80]!r}"
        for where, s in subjects
        if len(s) > MAX_SUBJECT
    ]


def main(argv: list[str]) -> int:
    if len(argv) == 2 and argv[0] == "--since":
        try:
            out = subprocess.run(
                ["git", "log", "--format=%h %s", f"{argv[1]}..HEAD"],
                capture_output=True,
                text=True,
                check=True,
            ).stdout
        except subprocess.CalledProcessError:  # a shallow clone without REV: check HEAD only
            out = subprocess.run(
                ["git", "log", "-1", "--format=%h %s"], capture_output=True, text=True, check=True
            ).stdout
        pairs = [ln.split(" ", 1) for ln in out.splitlines() if " " in ln]
        subjects = [(p[0], p[1]) for p in pairs]
    elif len(argv) == 1:
        with open(argv[0], encoding="utf-8") as f:
            lines = [ln for ln in f.read().splitlines() if not ln.startswith("#")]
        subjects = [("this commit", lines[0] if lines else "")]
    else:
        sys.stderr.write("usage: check_commit_subject.py MSGFILE | --since REV\n")
        return 2
    problems = _subject_problems(subjects)
    for p in problems:
        print(p)
    return 1 if problems else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))

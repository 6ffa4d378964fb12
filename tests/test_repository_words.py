"""The repository speaks of the product only: no word, in any tracked text file, about how it was made.

Flagged: development sessions and sittings ("the eleventh session", "this session's AMD EPYC", "since the
previous session"), issue numbers and CI anecdotes; and, outside the pages that record results
(``docs/results/``, ``bench/results/``) and ``CHANGELOG.md``, history: "previous default", commit hashes
named as points in the history, calendar dates. "Session" as a Zenoh session or a recorded cell session,
and "sitting" as a motion, pass.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
THIS = Path(__file__).resolve().relative_to(ROOT).as_posix()

ORDINAL = (r"(?:second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|eleventh|twelfth|thirteenth|"
           r"fourteenth|fifteenth|sixteenth|seventeenth|eighteenth|nineteenth|twentieth|\d+(?:st|nd|rd|th))")
DEICTIC = r"(?:this|that|these|those|previous|earlier|later)"
WORK = r"(?:development |work |working )?"
HARDWARE = r"(?:AMD|Intel|EPYC|Xeon|Ryzen|ARM|CPU|CPUs|machine|machines|hardware|cores)"

# (name, pattern): every pattern is about the project's making whatever the sentence around it
WORDS: list[tuple[str, re.Pattern]] = [(name, re.compile(p, re.IGNORECASE)) for name, p in [
    ("ordinal session", rf"\b{ORDINAL} {WORK}(?:session|sitting)s?\b"),
    ("session's machine or code",
     rf"\bsessions?['’]s? (?:own )?(?:{HARDWARE}|starting code|last code|code|reasons)\b"),
    ("session of the work", rf"\b(?:since|until|tried|moved)(?: in)?(?: an?| the)? {DEICTIC} {WORK}sessions?\b"
                            rf"(?![-'’ ]*(?:segment|recording|file|split|name|start|began|end))"
                            r"|\bruns (?:in )?this session\b|\(this session\)|\b(?:of|in) (?:the )?earlier sessions\b"
                            r"|\bearlier sessions?['’]?s? (?:p\d\d|figures|runs?|table|numbers|code)\b"),
    ("earlier session", rf"\b(?:an|the) (?:earlier|previous|later) {WORK}sessions?['’]?s?"
                        rf"(?![-'’ ]*(?:segment|recording|file|split|name|for|is|as))\b"),
    ("development session", r"\b(?:development|work|working) sessions?\b"),
    ("sitting", rf"\b(?:{DEICTIC}|same|last|next|one|each|every|per|a|the) sitting['’]?s?\b"
                r"(?! (?:person|people|pose|position|posture|down|still|subject))|\bsittings\b"),
    ("issue number", r"\b(?:issues?|pull request|bug|ticket)(?:[- ]#?|#)\d+\b|\b(?-i:PR)(?: #?|#)\d+\b"
                     r"|(?:fixes|closes|see|in) #\d+\b"
                     r"|\b(?:this|the) issue['’]s\b|\bwhen this issue\b"),
    ("CI anecdote", r"\b(?:in|on) (?-i:CI)\b|\b(?-i:CI) (?:run|machine|runner|failure|log|job)s?\b"
                    r"|\b(?:flaky|failed|fails|failing) (?:on|in) (?:the )?(?-i:CI)\b"
                    r"|\b(?:project|repository)['’]s (?-i:CI)\b"),
]]
# history, which only results pages and the changelog carry: an older default, a commit named as a point in
# the history, a date
HISTORY: list[tuple[str, re.Pattern]] = [
    ("previous default", re.compile(r"\b(?:previous|former|old|earlier)(?: [\w-]+)? defaults?\b|\bbecame the default\b|"
                                    r"\bthe default (?:since|until|then|became)\b|\bused to be the default\b",
                                    re.IGNORECASE)),
    ("this commit", re.compile(r"\b(?:this|that|the previous|an earlier) commit['’]s\b", re.IGNORECASE)),
    ("commit hash", re.compile(r"\b(?:commit|at|code|revision|rev|since|before|after|from)\s*[(`'\"]*"
                               r"(?=[0-9a-f]{0,39}\d)(?=[0-9a-f]{0,39}[a-f])[0-9a-f]{7,40}\b", re.IGNORECASE)),
    # a calendar date; one with a time of day after it is a log line's stamp (a log excerpt, a forged line)
    ("date", re.compile(r"\b(?:19|20)\d\d-[01]\d-[0-3]\d\b(?![T ]\d\d:\d\d)")),
]
HISTORY_ALLOWED = ("docs/results/", "bench/results/", "CHANGELOG.md", "README.md")  # README: its results table


def hits(line: str, path: str = "") -> list[str]:
    """The names of the patterns ``line`` (of the file ``path``, relative to the root) matches."""
    found = [name for name, p in WORDS if p.search(line)]
    if not path.startswith(HISTORY_ALLOWED):
        found += [name for name, p in HISTORY if p.search(line)]
    return found


def tracked_text_files() -> list[str]:
    """Every file git tracks or would track (not ignored), except binaries and this test."""
    try:
        out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                             capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout: nothing to list")
    return sorted({p for p in out.decode().split("\0") if p and p != THIS and (ROOT / p).is_file()})


def read_text(path: Path) -> str | None:
    data = path.read_bytes()
    if b"\0" in data:
        return None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


def test_no_tracked_file_speaks_of_how_the_project_was_made():
    files = tracked_text_files()
    assert len(files) > 50 and "edge/config.py" in files  # the listing found the repository
    found = []
    for rel in files:
        text = read_text(ROOT / rel)
        for number, line in enumerate((text or "").splitlines(), 1):
            if names := hits(line, rel):
                found.append(f"{rel}:{number}: [{', '.join(names)}] {line.strip()[:120]}")
    assert not found, f"{len(found)} lines speak of the project's making:\n" + "\n".join(found)


MAKING = [
    "one run on this session's AMD EPYC, the final models",
    "the eleventh session: 6.2-6.4/s, 307 ms",
    "**Thirteenth session: the call alone at the pipeline's load**",
    "met since the 11th session.",
    "Since the twelfth session `auto` is the default",
    "(torch in the eleventh work session)",
    "the ten-issue-9 weights, an EPYC of an earlier session): best model",
    "an earlier session's Intel Xeon (AVX-512, no AMX)",
    "the previous session's EPYC took ~23 ms",
    "the speed moved by up to 40% between runs this session",
    "Tried this session and not kept",
    "the session's starting code (`0826bb8`, a ...)",
    "in a development session",
    "and this code alternately, twice, one sitting:",
    "The same sitting, runs before that table",
    "Only rows of one sitting compare",
    "across sittings",
    "what issue 7 found getting through",
    "as in the field: issue 7, item 8",
    "issue 10's next steps",
    "fixed in #42",
    "the previous default was 2 threads",
    "it became the default after the pairs",
    "this test was flaky on CI",
    "a CI run saw calls at 3x their time",
    "a loaded CI machine can leave the tracks",
    "Bounds for a loaded machine: runs on 2026-12-15 saw a median of 0.29 s",
    "(at commit 3f9c2e1 and at the one before)",
    "measured at 0826bb8d on the Xeon",
    "see PR #12 for the reasons",
    "the four-block student (the previous edge default)",
    "This session the default became two model processes",
    "What moved in that session, each measured:",
    "the AVX-512 Xeon of earlier sessions",
    "close to, not the same as, earlier sessions' p99 over all",
    "That run predates the model process (this session): a swap now",
    "No rmw_zenoh installation was available to this project's CI",
    "when this issue was filed (0.6766)",
    "the issue's bar is 2%",
    "the two-block default's figures: this commit's models on an AMD EPYC",
]
PRODUCT = [
    "Every session is recorded to recordings/",
    "each session is a subject; the last session is the test split and the one before it validation",
    "the last session for test and the one before for validation",
    "one session only: no held-out test data (record another session, or name one with --test)",
    "uint64 predictions_scored     # this session",
    "uint32 model_swaps            # hot swaps this session (SIGHUP, the file replaced, or a model query)",
    "Delete the oldest finished segments (edge-*.mcap, this session's or earlier ones)",
    "earlier sessions' segments, oldest first",
    "the session's live score, global positions",
    "over the last window_s seconds and the whole session",
    "the cell's held-out session and the validation session",
    "the sessions are split into train / validation / test",
    "The session is built in one place (edge/io/zenoh_session.py)",
    "with zenoh.open(conf) as session:",
    "cannot open the Zenoh session: the file names no endpoint",
    "tests/conftest.py: @pytest.fixture(scope=\"session\")",
    "time.sleep(1.1)  # session names have a one-second resolution: the next one is another session",
    "walking, running, sitting, drinking, boxing and the like",
    "a sitting person is tracked like a standing one",
    "issue a new server certificate, or delete ca.pem to start a new CA",
    'MODEL, ZERO, TRUTH = "#1f6fb4", "#d9822b", "#222222"',
    'color="#555555"',
    "RIHS01_5f0dbd7e8a3f4c3b1b3e6c6ad9a4c4f0e5b6a7c8d9e0f1a2b3c4d5e6f7a8b9c0",
    "sha256 9c1d4e2b7a6f3e8d0c5b4a39281706f5e4d3c2b1a0f9e8d7c6b5a4938271605f",
    "x\\n2026-12-15 00:00:00,000 ERROR edge: predictor stopped",
    "2026-12-15T08:30:00 INFO edge: serving",
    "recordings/edge-20261203-090000-13-000.mcap",
    "a track predicted at 1000000 frames",
    "if key in ci: return pr2",
    "abc in circuits, the issue tracker of the Zenoh project",
    "segments of the same session share its name",
    "the coverage measured in this session",
    "the swaps since this session started",
]


@pytest.mark.parametrize("line", MAKING)
def test_the_matcher_flags_words_about_the_making(line):
    assert hits(line, "edge/example.py"), line


@pytest.mark.parametrize("line", PRODUCT)
def test_the_matcher_passes_product_words(line):
    assert not hits(line, "edge/example.py"), (line, hits(line, "edge/example.py"))


def test_results_pages_and_the_changelog_may_name_commits_and_dates():
    line = "`python -m bench.pipeline --tracks 1 4` at commit 3f9c2e1 on 2026-12-15, an AMD EPYC 7B13 (2 cores)"
    assert hits(line, "edge/example.py") == ["commit hash", "date"]
    assert hits("2 threads, the previous default", "edge/example.py") == ["previous default"]
    assert hits("2 threads, the previous default", "CHANGELOG.md") == []
    for path in ("docs/results/pipeline.md", "bench/results/pipeline.json", "CHANGELOG.md"):
        assert hits(line, path) == []
    assert hits("the eleventh session's figures", "docs/results/pipeline.md") == ["ordinal session"]

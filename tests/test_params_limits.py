"""Bounded params (issue 28, items 6 and 7): every bad params file is one error line, quickly.

Each case is the real broken input, written next to the repo's params.yaml: a billion-laughs
alias bomb (10^6 and 10^9 values from a 13 kB file), a 2 MiB file, UTF-16 and Latin-1 text,
nesting 5,000 deep, misspelled top-level sections and counts far past any use. Each must end
in one ``error: ...`` line naming the file or key, in milliseconds (before the limits, the
10^9 bomb ran for minutes and the 10^6 one printed 3 MB).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest
import yaml
from conftest import PARAMS_FILE, SECTIONS, override_params
from test_defaults import NOT_SECTIONS

from pipeline.cluster.task import RECORD_SECTION
from pipeline.collect.collection import CollectConfig
from pipeline.core.config import (
    MAX_ALIAS_NODES,
    MAX_DEPTH,
    MAX_MESSAGE_CHARS,
    SHOWN_CHARS,
    TOP_LEVEL_KEYS,
    TYPED_SECTIONS,
    ConfigError,
    Params,
    read_params,
    shown,
)
from pipeline.edges.cli import run_stage
from pipeline.tools import check_params
from pipeline.tools.preset import apply_profile

REPO = Path(__file__).resolve().parents[1]
BASE = PARAMS_FILE.read_text()


def one_error_line(err: str) -> str:
    """The single ``error:`` line of a stage's stderr (no traceback, nothing long)."""
    assert "Traceback" not in err, err
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1, err
    assert len(err) < 1100, err[:2000]  # MAX_MESSAGE_CHARS and "error: "
    return errors[0]


def run_check(path: Path, capsys: pytest.CaptureFixture[str]) -> str:
    """``python -m pipeline.tools.check_params --params path`` in-process: rc 2 and its one error line."""
    assert run_stage(check_params.main, ["--params", str(path)]) == 2
    return one_error_line(capsys.readouterr().err)


def billion_laughs(levels: int) -> tuple[str, str]:
    """Anchors a..: ``a`` is 10 values, each next one 10 aliases of the one before (10^levels values)."""
    names = "abcdefghijklmnop"[:levels]
    lines = [f"{names[0]}: &{names[0]} [1,1,1,1,1,1,1,1,1,1]"]
    lines += [f"{n}: &{n} [" + ",".join([f"*{prev}"] * 10) + "]" for prev, n in zip(names, names[1:], strict=False)]
    return "\n".join(lines) + "\n", names[-1]


def write_params(tmp_path: Path, text: str, name: str = "params.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# --------------------------------------------------------------------------- aliases


@pytest.mark.parametrize("levels", [6, 9])
def test_billion_laughs_is_refused_before_it_is_expanded(tmp_path: Path, capsys: pytest.CaptureFixture[str], levels: int) -> None:
    """The issue's file: the anchors, then params.yaml with ``collect.n_episodes: *<last>``."""
    anchors, last = billion_laughs(levels)
    path = write_params(tmp_path, anchors + BASE.replace("  n_episodes: 170", f"  n_episodes: *{last}"))
    assert path.stat().st_size < 16_000  # the repo's params.yaml and the anchors: a small file
    with pytest.raises(ConfigError) as info:
        Params.read(path).section(CollectConfig, "collect")
    message = str(info.value)
    assert message.startswith(f"{path}: line 4: YAML aliases expand to more than {MAX_ALIAS_NODES} values (at *c)")
    assert len(message) < 200 and "\n" not in message
    line = run_check(path, capsys)
    assert line == f"error: {message}"


def test_aliases_within_the_limit_load(tmp_path: Path) -> None:
    """An anchor used a few times (one colour for two materials) is ordinary YAML and still loads."""
    text = BASE.replace("rgba: [0.8, 0.08, 0.08, 1.0]", "rgba: &red [0.8, 0.08, 0.08, 1.0]")
    text = text.replace("rgba: [0.95, 0.85, 0.1, 1.0]", "rgba: *red")
    data = read_params(write_params(tmp_path, text))
    assert data["sim"]["materials"]["elastic"]["rgba"] == [0.8, 0.08, 0.08, 1.0]


def test_a_value_under_the_alias_limit_is_quoted_cut(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """1,000 values by aliases pass the composer, then fail the type check: the message quotes 80 characters."""
    anchors, last = billion_laughs(3)
    path = write_params(tmp_path, anchors + BASE.replace("  n_episodes: 170", f"  n_episodes: *{last}"))
    with pytest.raises(ConfigError, match=r"^collect\.n_episodes: expected an integer, got \[\[\[1, 1, ") as info:
        Params(yaml.safe_load(path.read_text())).section(CollectConfig, "collect")
    assert len(str(info.value)) <= len("collect.n_episodes: expected an integer, got ") + SHOWN_CHARS + 1
    assert str(info.value).endswith("…")
    # Through the file, the anchors are unknown top-level sections, named first.
    assert run_check(path, capsys).startswith(f"error: a: unknown section in {path} (known: augment, baseline, ")


def test_an_alias_inside_its_own_anchor_is_refused(tmp_path: Path) -> None:
    path = write_params(tmp_path, BASE.replace("ratios: [1, 4, 8]", "ratios: &r [1, 4, *r]"))
    with pytest.raises(ConfigError, match=r"line 6: alias \*r is inside its own anchor"):
        read_params(path)


def test_long_values_are_cut_in_messages() -> None:
    assert len(shown("x" * 10_000)) <= SHOWN_CHARS + 1
    nested = shown([[list(range(1000))] * 1000] * 1000)
    assert nested.startswith("[[[0, 1, 2") and len(nested) <= SHOWN_CHARS + 1
    assert shown("soft") == "'soft'"  # short values read as before
    with pytest.raises(ConfigError) as info:
        Params({"collect": {"n_episodes": "9" * 100_000}}).section(CollectConfig, "collect")
    assert len(str(info.value)) < 200


def test_a_message_that_quotes_a_raw_value_is_cut_too(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A 100 kB device string, quoted raw by its section's check: the message stops at MAX_MESSAGE_CHARS."""
    line = run_check(_with(tmp_path, {"train.execution.device": "x" * 100_000}), capsys)
    assert line.startswith("error: train.execution.device: must be cpu, cuda or cuda:N, got 'xxx")
    assert len(line) == len("error: ") + MAX_MESSAGE_CHARS + 1 and line.endswith("…")


# --------------------------------------------------------------------------- size, encoding, depth, syntax


def test_a_2_mib_params_file_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write_params(tmp_path, BASE + "# " + "x" * (2 << 20) + "\n")
    assert run_check(path, capsys) == f"error: {path}: 2.0 MiB, over the 1 MiB limit of a params file"


@pytest.mark.parametrize(
    ("encoding", "why"),
    [
        ("utf-16", "this one is UTF-16 (a byte order mark); save it as UTF-8"),
        ("latin-1", "byte 7 is 0xe8; save it as UTF-8"),
    ],
)
def test_a_params_file_that_is_not_utf8_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], encoding: str, why: str
) -> None:
    path = tmp_path / "params.yaml"
    path.write_bytes(("# Paramètres\n" + BASE).encode(encoding))
    assert run_check(path, capsys) == f"error: {path}: a params file must be UTF-8 text, {why}"


@pytest.mark.parametrize("style", ["flow", "block"])
def test_nesting_5000_deep_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str], style: str) -> None:
    """The issue's 5,000 levels (a RecursionError of 2,991 lines); block style at 1,000 levels fits in 1 MiB."""
    if style == "flow":
        deep = "[" * 5000 + "]" * 5000
        text = BASE.replace("  n_episodes: 170", f"  n_episodes: {deep}")
    else:
        text = BASE + "".join(f"{' ' * i}k{i}:\n" for i in range(1000)) + " " * 1000 + "v: 1\n"
    path = write_params(tmp_path, text)
    line = run_check(path, capsys)
    assert line.startswith(f"error: {path}: line ") and line.endswith(f"nested deeper than {MAX_DEPTH} levels")


def test_invalid_yaml_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write_params(tmp_path, BASE + "collect2: [unclosed\n")
    line = run_check(path, capsys)
    assert line.startswith(f"error: {path}: not valid YAML: line ") and "expected ',' or ']'" in line


def test_python_tags_stay_refused_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write_params(tmp_path, BASE + "x: !!python/object/apply:os.system ['touch PWN']\n")
    assert "could not determine a constructor" in run_check(path, capsys)
    assert not (tmp_path / "PWN").exists() and not Path("PWN").exists()


# --------------------------------------------------------------------------- top-level sections


@pytest.mark.parametrize(("typo", "meant"), [("colect", "collect"), ("trian", "train"), ("evalute", "evaluate")])
def test_a_misspelled_section_is_named_with_a_hint(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], typo: str, meant: str
) -> None:
    path = write_params(tmp_path, BASE + f"{typo}:\n  seed: 3\n")
    expected = f"error: {typo}: unknown section in {path} (did you mean {meant!r}?)"
    assert run_check(path, capsys) == expected
    with pytest.raises(ConfigError, match=rf"^{typo}: unknown section"):
        Params.read(path)  # every stage's door, not only the check


def test_an_unknown_section_without_a_close_match_lists_the_known(tmp_path: Path) -> None:
    path = write_params(tmp_path, BASE + "zzz: 1\n")
    with pytest.raises(ConfigError, match=r"^zzz: unknown section in .* \(known: augment, baseline, cluster, collect"):
        read_params(path)


def test_the_known_sections_are_the_pipeline_s() -> None:
    """One list: the typed sections of the check, of the tests and of the loader agree, and the
    sweep's node record and the tables dvc.yaml reads are allowed."""
    assert set(check_params.SECTIONS) == set(SECTIONS) == TYPED_SECTIONS
    assert all(check_params.SECTIONS[name] is SECTIONS[name] for name in SECTIONS)
    assert TOP_LEVEL_KEYS == TYPED_SECTIONS | NOT_SECTIONS | {RECORD_SECTION}


@pytest.mark.parametrize("profile", [None, "tiny", "paper", "data_curve"])
def test_every_shipped_params_passes_the_check(tmp_path: Path, capsys: pytest.CaptureFixture[str], profile: str | None) -> None:
    path = write_params(tmp_path, BASE)
    if profile is not None:
        apply_profile(profile, path, REPO / "profiles")
    # The node record a sweep adds (pipeline.cluster.task.record_overrides).
    data: dict[str, Any] = read_params(path)
    data[RECORD_SECTION] = {"node_id": "abc", "node_ip": "127.0.0.2", "sweep": "s", "attempt": 1}
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    assert run_stage(check_params.main, ["--params", str(path)]) == 0
    assert capsys.readouterr().out == f"{path}: ok\n"


def test_a_profile_is_bounded_like_params(tmp_path: Path) -> None:
    profiles = tmp_path / "profiles"
    profiles.mkdir()
    (profiles / "typo.yaml").write_text("colect: {n_episodes: 3}\n")
    params = write_params(tmp_path, BASE)
    with pytest.raises(ConfigError, match=r"^colect: unknown section in .*typo\.yaml \(did you mean 'collect'\?\)"):
        apply_profile("typo", params, profiles)
    with pytest.raises(ConfigError, match=r"^profile: must be a plain name"):
        apply_profile("../etc/x", params, profiles)
    assert params.read_text() == BASE


# --------------------------------------------------------------------------- counts


def _with(tmp_path: Path, overrides: Mapping[str, Any]) -> Path:
    return write_params(tmp_path, yaml.safe_dump(override_params(yaml.safe_load(BASE), overrides), sort_keys=False))


@pytest.mark.parametrize(
    ("key", "value", "bound"),
    [
        ("collect.n_episodes", 10**12, 100_000),
        ("collect.workers", 10**6, 256),
        ("collect.sessions", 10**9, 10_000),
        ("collect.seed", 2**40, 2**32 - 1),
        ("ingest.n_test_episodes", 10**12, 100_000),
        ("tracker.min_points", 10**12, 1_000_000),
        ("augment.max_future_episodes", 10**12, 100_000),
        ("train.td3plusbc.n_steps", 10**12, 100_000_000),
        ("train.td3plusbc.batch_size", 10**9, 65_536),
        ("train.execution.workers", 10**6, 256),
        ("evaluate.seed", 2**40, 2**32 - 1),
        ("report.bootstrap_seed", 2**40, 2**32 - 1),
        ("logs.chunk_size_bytes", 2**40, 1 << 30),
    ],
)
def test_counts_have_upper_bounds(tmp_path: Path, capsys: pytest.CaptureFixture[str], key: str, value: int, bound: int) -> None:
    """``collect.n_episodes: 1000000000000`` asked numpy for 7.28 TiB; now it is a named error."""
    line = run_check(_with(tmp_path, {key: value}), capsys)
    assert line == f"error: {key}: must be <= {bound}, got {value}"


def test_ratios_are_bounded_numbers(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run_check(_with(tmp_path, {"ratios": [1, 4, 10**6]}), capsys) == "error: ratios[2]: must be <= 100.0, got 1000000.0"
    assert run_check(_with(tmp_path, {"ratios": [1, "8;id"]}), capsys) == "error: ratios[1]: expected a number, got '8;id'"
    line = run_check(_with(tmp_path, {"experiments.soft-1x-a2p5-s0.seed": 2**40}), capsys)
    assert line == f"error: experiments.soft-1x-a2p5-s0.seed: must be <= {2**32 - 1}, got {2**40}"


@pytest.mark.parametrize(
    ("text", "why"), [("1e12", "expected an integer, got '1e12'"), ("1.0e+12", "expected an integer, got 1000000000000.0")]
)
def test_n_episodes_1e12_as_written_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, why: str) -> None:
    """The issue's spelling: YAML 1.1 reads ``1e12`` as a string and ``1.0e+12`` as a float; neither is a count."""
    path = write_params(tmp_path, BASE.replace("  n_episodes: 170", f"  n_episodes: {text}"))
    assert run_check(path, capsys) == f"error: collect.n_episodes: {why}"

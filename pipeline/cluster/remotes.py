"""The git and DVC remotes of a sweep, as every node must see them.

Contract
--------
* :func:`resolve_git_remote` turns ``--git-remote`` (a remote name of the
  submitting repository, default ``origin``, or a URL or path) into the URL
  the nodes clone from; a local path becomes absolute. A value or URL that
  starts with ``-`` is refused (:func:`check_not_option`): git would read it
  as an option (``--upload-pack=<command>`` runs that command). Every git
  call here and in :mod:`pipeline.cluster.task` also puts ``--`` (or
  ``--end-of-options``) before its positionals.
* :func:`resolve_dvc_remote` turns ``--dvc-remote`` (a DVC remote name,
  default the repository's default remote, or a URL or path) into a
  :class:`DvcRemote`: its URL (a relative local path resolved the way DVC
  does, against ``.dvc/``), its other non-secret settings (an S3 endpoint,
  say), and its name here, which collecting needs. Credentials are never
  copied: each node reads its own (``~/.aws``, environment variables).
* :func:`exp_ref` is the git ref DVC keeps an experiment under:
  ``refs/exps/<baseline[:2]>/<baseline[2:]>/<name>``.
* :func:`remote_refs` lists a remote's refs (``git ls-remote``) and
  :func:`check_commit_pushed` fails with a ConfigError unless the remote has
  the commit the sweep runs (the nodes can only clone what was pushed).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.cluster.procs import CommandError, dvc_command, run_captured
from pipeline.core.config import ConfigError

# Settings never copied to the nodes (DVC's remote options holding secrets).
_SECRET = re.compile(r"secret|password|token|key_id|credential|passphrase|private_key", re.IGNORECASE)
_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://|^[^/]+@[^/]+:")  # scheme://… or user@host:path (scp-like)


@dataclass(frozen=True)
class DvcRemote:
    """A DVC remote as the nodes configure it (``dvc remote add --local``)."""

    url: str
    name: str | None = None  # its name in the submitting repository, when it has one
    options: dict[str, str] = field(default_factory=dict)  # remote.<name>.<option> except url and secrets


def git(repo: Path, *args: str, timeout_s: float = 300.0) -> str:
    return run_captured(["git", "-C", str(repo), *args], timeout_s=timeout_s).strip()


def is_url(text: str) -> bool:
    return bool(_URL.match(text))


def check_not_option(text: str, flag: str) -> str:
    """``text``, unless it starts with ``-`` (after blanks): then a one-line ConfigError naming ``flag``."""
    if text.lstrip().startswith("-"):
        shown = text if len(text) <= 60 else text[:57] + "..."
        raise ConfigError(
            f"{flag}: {shown!r} starts with '-', which git or DVC would read as an option; give a remote name, URL or path"
        )
    return text


def _local_url(text: str, base: Path) -> str:
    path = Path(text).expanduser()
    return str((path if path.is_absolute() else base / path).resolve())


def resolve_git_remote(repo: Path, remote: str = "origin") -> str:
    """URL of ``remote`` (a remote name of ``repo``, or a URL or path)."""
    check_not_option(remote, "--git-remote")
    names = git(repo, "remote").split()
    if remote in names:
        url = check_not_option(git(repo, "remote", "get-url", "--", remote), f"--git-remote {remote} (its url)")
        return url if is_url(url) else _local_url(url, repo)
    if is_url(remote):
        return remote
    if Path(remote).expanduser().exists():
        return _local_url(remote, Path.cwd())
    known = ", ".join(names) or "none"
    raise ConfigError(f"--git-remote: {remote!r} is neither a git remote of {repo} (known: {known}) nor a URL or existing path")


def dvc_config(repo: Path) -> dict[str, str]:
    """``dvc config --list`` of ``repo`` (all levels merged) as ``{key: value}``."""
    try:
        text = run_captured(dvc_command("config", "--list"), cwd=repo, timeout_s=60)
    except CommandError as exc:
        raise ConfigError(f"{repo}: cannot read the DVC config ({exc})") from None
    out = {}
    for line in text.splitlines():
        key, sep, value = line.partition("=")
        if sep:
            out[key.strip()] = value.strip()
    return out


def resolve_dvc_remote(repo: Path, remote: str | None = None) -> DvcRemote:
    """``remote`` (a DVC remote name, a URL or a path; default: the repo's default remote) as a :class:`DvcRemote`."""
    if remote is not None:
        check_not_option(remote, "--dvc-remote")
    config = dvc_config(repo)
    names = sorted({k.split(".")[1] for k in config if k.startswith("remote.") and k.count(".") >= 2})
    name = remote if remote is not None else config.get("core.remote")
    if name is None:
        raise ConfigError(f"--dvc-remote: {repo} has no default DVC remote; give one (dvc remote add -d <name> <url>)")
    if name in names:
        options = {k.split(".", 2)[2]: v for k, v in config.items() if k.startswith(f"remote.{name}.") and not _SECRET.search(k)}
        url = check_not_option(options.pop("url", ""), f"--dvc-remote {name} (its url)")
        if not url:
            raise ConfigError(f"--dvc-remote: remote {name!r} has no url")
        return DvcRemote(url if is_url(url) else _local_url(url, repo / ".dvc"), name, options)
    url = name if is_url(name) else _local_url(name, Path.cwd())
    # A URL given directly: the nodes need only the URL, collecting needs its name here.
    for other in names:
        known = config.get(f"remote.{other}.url", "")
        if known and (known if is_url(known) else _local_url(known, repo / ".dvc")) == url:
            return DvcRemote(url, other)
    if not is_url(name) and not Path(url).exists():
        raise ConfigError(
            f"--dvc-remote: {name!r} is neither a DVC remote of {repo} (known: {', '.join(names) or 'none'}) nor a URL or existing path"
        )
    return DvcRemote(url, None)


def exp_ref(baseline: str, name: str) -> str:
    return f"refs/exps/{baseline[:2]}/{baseline[2:]}/{name}"


def remote_refs(url: str, *patterns: str, cwd: Path | None = None) -> dict[str, str]:
    """``{ref: sha}`` of the remote's refs (matching ``patterns``, git ls-remote globs)."""
    text = run_captured(["git", "ls-remote", "--", url, *patterns], cwd=cwd, timeout_s=120)
    out = {}
    for line in text.splitlines():
        sha, _, ref = line.partition("\t")
        if ref:
            out[ref.strip()] = sha.strip()
    return out


def check_commit_pushed(repo: Path, url: str, commit: str) -> None:
    """ConfigError unless ``commit`` is reachable from a branch or tag of the remote at ``url``."""
    try:
        refs = remote_refs(url, "refs/heads/*", "refs/tags/*", cwd=repo)
    except CommandError as exc:
        raise ConfigError(f"--git-remote {url}: cannot list its refs ({exc})") from None
    for sha in set(refs.values()):
        if sha == commit:
            return
        try:
            git(repo, "merge-base", "--is-ancestor", "--", commit, sha)
            return
        except CommandError:
            continue  # not an ancestor, or a tip this clone has not fetched
    raise ConfigError(f"commit {commit[:12]} is not in the git remote {url}: the nodes clone from it (git push it first)")

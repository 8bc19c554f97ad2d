"""Docs that run: every CLI flag and every curl line of README.md and deploy/README.md (issue 24).

- Every `--flag` the README names in backticks is an option of `voxlight render` or
  `voxlight serve`; every `voxlight ...` command line of its shell blocks parses with the CLI's
  own parser; the `deploy/cluster.py` options deploy/README.md names parse with its parser and
  the `make cluster` variables exist in the Makefile.
- Every curl line is run, as written (with `$U` the address of a server with the tests' numpy
  renderer, `<id>` an uploaded volume, `127.0.0.1:8001` a replica's address, the example files
  made here), and answers below 400; a line for a PACS (`/dicomweb/<source>/...`: no PACS here)
  is checked against the routes of the API description, method and path.  The batch client's
  `--server` line is run too.

You should see: a flag the README names that the CLI lacks (it named `--lao-radius` for
`--lao-radius-mm`) or a curl line the service refuses fail this test, with the line.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DEPLOY_README = ROOT / "deploy" / "README.md"


def shell_lines(path: Path) -> list[str]:
    """The command lines of a Markdown file's ```sh blocks (continuations joined)."""
    lines, block = [], None
    for raw in path.read_text().splitlines():
        if raw.startswith("```"):
            block = [] if raw.strip() == "```sh" and block is None else None
            continue
        if block is None:
            continue
        if lines and lines[-1].endswith("\\"):
            lines[-1] = lines[-1][:-1] + " " + raw.strip()
        elif lines and not _closed(lines[-1]):  # a quoted string over several lines
            lines[-1] += "\n" + raw.strip()
        else:
            lines.append(raw.strip())
    return [ln for ln in lines if ln and not ln.startswith("#")]


def _closed(line: str) -> bool:
    try:
        shlex.split(line, comments=True)
        return True
    except ValueError:
        return False


def commands(line: str) -> list[list[str]]:
    """The simple commands of a shell line (split at ; | &&), comments dropped."""
    lex = shlex.shlex(line, posix=True, punctuation_chars=";|&")
    lex.whitespace_split = True
    lex.commenters = "#"
    out, cur = [], []
    for tok in lex:
        if tok in (";", "|", "&&", "||"):
            out.append(cur)
            cur = []
        else:
            cur.append(tok)
    out.append(cur)
    return [c for c in out if c]


def backticked_flags(text: str) -> set[str]:
    return {f for span in re.findall(r"`([^`\n]+)`", text) for f in re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", span)}


# --------------------------------------------------------------------------- the command line

def _cli_options() -> tuple[set[str], set[str]]:
    from voxlight.cli import build_parser
    from voxlight.service.app import build_parser as serve_parser

    from voxlight.params import flat_params

    render = build_parser()._subparsers._group_actions[0].choices["render"]
    frame = {p.name for p in flat_params()}
    # a frame parameter by its own name (`--lao-radius-mm`), not by an alias the CLI also takes
    names = {s for a in render._actions for s in a.option_strings
             if a.dest not in frame or s.removeprefix("--no-").removeprefix("--") == a.dest.replace("_", "-")}
    return names, {s for a in serve_parser()._actions for s in a.option_strings}


def test_every_flag_the_readme_names_is_an_option_of_the_cli():
    render, serve = _cli_options()
    text = README.read_text()
    section = text[text.index("## Command line"):]
    section = section[:section.index("\n## ", 4)]
    unknown = sorted(backticked_flags(section) - render)
    assert not unknown, f"README's Command line section names flags `voxlight render` lacks: {unknown}"
    make_and_serve = text[:text.index("## Command line")]
    assert not sorted(backticked_flags(make_and_serve) - render - serve)


def test_every_voxlight_command_line_of_the_readme_parses():
    from voxlight.cli import build_parser
    from voxlight.service.app import build_parser as serve_parser

    checked = 0
    for path in (README, DEPLOY_README):
        for line in shell_lines(path):
            for cmd in commands(line):
                if not cmd[0].endswith("voxlight"):
                    continue
                args = [("http://127.0.0.1:1" if a == "$U" else a) for a in cmd[1:]]
                try:
                    if args[0] == "serve":
                        serve_parser().parse_args(args[1:])
                    else:
                        build_parser().parse_args(args)
                except SystemExit:
                    pytest.fail(f"{path.name}: `{line}` does not parse")
                checked += 1
    assert checked >= 8


def test_the_cluster_options_and_make_variables_of_deploy_readme_exist():
    sys.path.insert(0, str(ROOT / "deploy"))
    import cluster  # deploy/cluster.py

    text = DEPLOY_README.read_text()
    para = text[text.index("Options of `deploy/cluster.py`"):]
    para = para[:para.index("\n\n")]
    spans = [s for s in re.findall(r"`([^`]+)`", para) if s.startswith("--")]
    assert len(spans) >= 4
    for span in spans:
        args = [a.replace("HOST", "127.0.0.1").replace("DIR", "/tmp/x") for a in shlex.split(span)
                if a != "..."]
        args = [a if a != "--run-arg" else "--run-arg=--x" for a in args]
        try:
            cluster.build_parser().parse_args(args)
        except SystemExit:
            pytest.fail(f"deploy/README.md: `{span}` is not an option of deploy/cluster.py")
    makefile = (ROOT / "Makefile").read_text()
    for var in set(re.findall(r"\b(CLUSTER_[A-Z]+)=", text)):
        assert re.search(rf"^{var}\s*\?=", makefile, re.M), var


# --------------------------------------------------------------------------- the curl lines

def _example_files(cwd: Path) -> None:
    import zipfile

    import nibabel as nib

    x, y, z = np.meshgrid(*(np.linspace(-1, 1, 24),) * 3, indexing="ij")
    a = np.where(x * x + y * y + z * z < 0.6, 300, -1000).astype(np.int16)
    nib.save(nib.Nifti1Image(a, np.diag([2.0, 2.0, 2.0, 1.0])), str(cwd / "cthead.nii.gz"))
    with zipfile.ZipFile(cwd / "series.zip", "w") as zf:
        zf.write(cwd / "cthead.nii.gz", "head.nii.gz")
    labels = np.where(x * x + y * y + z * z < 0.3, 5, np.where(x > 0.5, 20, 0)).astype(np.uint8)  # on its grid
    nib.save(nib.Nifti1Image(labels, np.diag([2.0, 2.0, 2.0, 1.0])), str(cwd / "seg.nii.gz"))
    (cwd / "labels.json").write_text(json.dumps({"5": "liver", "20": "colon"}))


def _route_matches(routes, method: str, path: str) -> bool:
    """Whether the app answers `method path` (routes: service.openapi.route_table)."""
    for template, methods in routes:
        pattern = "^" + "/".join("[^/]+" if seg.startswith("{") else re.escape(seg)
                                 for seg in template.split("/")) + "$"
        if re.match(pattern, path) and methods is not None and method in methods:
            return True
    return False


def _method_and_path(cmd: list[str]) -> tuple[str, str]:
    method = "GET"
    url = next(a for a in cmd if a.startswith("$U") or a.startswith("http"))
    if "-X" in cmd:
        method = cmd[cmd.index("-X") + 1]
    elif "-F" in cmd or "-d" in cmd:
        method = "POST"
    path = re.sub(r"^(\$U|https?://[^/]+)", "", url).split("?")[0]
    return method, path


@pytest.mark.http
def test_every_curl_line_of_the_readmes_runs(tmp_path):
    import httpx

    from service_process import ServiceProcess

    _example_files(tmp_path)
    (tmp_path / "scratch").mkdir()
    with ServiceProcess(tmp_path / "data", tmp_path / "server.log", fake_renderer=True) as server:
        from voxlight.service.app import create_app
        from voxlight.service.openapi import route_table
        from voxlight.service.settings import Settings

        routes = route_table(create_app(Settings(data_dir=tmp_path / "unused")))
        env = {"U": server.url, "O": f"--create-dirs -o {tmp_path / 'scratch'}", "STUDY": "1.2.3", "SERIES": "4.5.6"}
        host = server.url.removeprefix("http://")
        volume_id = segmentation_id = None
        lines = [(p, ln) for p in (README, DEPLOY_README) for ln in shell_lines(p) if "curl " in ln]
        lines.sort(key=lambda pl: "-X DELETE" in pl[1])  # the delete of <id> after the lines that use it
        ran = checked = 0
        for path, line in lines:
            for cmd in commands(line):
                if cmd[0] != "curl":
                    continue
                args = []
                for a in cmd[1:]:
                    if a.startswith("$O"):  # unquoted: the shell splits it into words
                        args += shlex.split(env["O"] + a[2:])
                        continue
                    for name, value in env.items():
                        a = a.replace(f"${name}", value)
                    a = a.replace("127.0.0.1:8001", host)
                    if "<id>" in a:
                        assert volume_id is not None, "an upload line comes first"
                        a = a.replace("<id>", volume_id)
                    if "<sid>" in a:
                        assert segmentation_id is not None, "the segmentation's upload line comes first"
                        a = a.replace("<sid>", segmentation_id)
                    args.append(a)
                method, route = _method_and_path(cmd)
                template = route.replace("<id>", "x").replace("<sid>", "x").replace("$STUDY", "s").replace("$SERIES", "s")
                assert _route_matches(routes, method, template), f"{path.name}: no route for `{line}`"
                checked += 1
                if re.match(r"^/dicomweb/[^/]+/", route):
                    continue  # a PACS's series: no PACS here (tests/test_dicomweb.py runs them on Orthanc)
                out = subprocess.run(["curl", "-sS", "-w", "\n%{http_code}", *args], cwd=tmp_path,
                                     capture_output=True, timeout=120)
                status = int(out.stdout.rsplit(b"\n", 1)[-1] or 0)
                assert out.returncode == 0 and 200 <= status < 400, \
                    f"{path.name}: `{line}` -> {status} {out.stdout[-300:]!r} {out.stderr[-300:]!r}"
                if "file=@cthead.nii.gz" in args:  # the upload whose id the later lines' <id> stands for
                    volume_id = json.loads(out.stdout.rsplit(b"\n", 1)[0])["id"]
                if "file=@seg.nii.gz" in args:  # the segmentation <sid> stands for
                    segmentation_id = json.loads(out.stdout.rsplit(b"\n", 1)[0])["id"]
                ran += 1
        assert ran >= 20 and checked >= ran + 3, (ran, checked)
        client = [ln for ln in shell_lines(README) if "--server $U" in ln]
        assert client, "the README's batch client line"
        for line in client:
            cmd = commands(line)[0]
            args = [server.url if a == "$U" else str(tmp_path / a) if a.startswith("scratch/") else a for a in cmd]
            exe = Path(sys.executable).with_name("voxlight")
            out = subprocess.run([str(exe), *args[1:]], cwd=tmp_path, capture_output=True, timeout=300,
                                 env={**os.environ, "PYTHONPATH": str(ROOT / "tests")})
            assert out.returncode == 0, (line, out.stderr[-500:])

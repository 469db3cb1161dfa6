"""docs/protocol.md is the specification: its tables match the code, and the conformance client
is written from it alone (imports nothing of the project)."""

from __future__ import annotations

import ast
import dataclasses
import re
import sys
from pathlib import Path

import pytest

from controller_service.laws import LAWS
from controller_service.protocol import ERROR_CODES, PROTOCOL_VERSION

ROOT = Path(__file__).resolve().parents[1]
DOC = (ROOT / "docs" / "protocol.md").read_text(encoding="utf-8")
CONFORMANCE = ROOT / "tests" / "conformance"


def section(title: str) -> str:
    start = DOC.index(title)
    end = DOC.find("\n## ", start + 1)
    return DOC[start:end if end >= 0 else None]


def test_the_doc_names_the_current_version():
    assert DOC.startswith(f"# Controller service protocol (version {PROTOCOL_VERSION})")
    assert f"| {PROTOCOL_VERSION} (" in section("## 1. Versions")


def test_the_error_code_table_is_the_codes_of_the_service():
    documented = re.findall(r"^\| `([a-z_]+)` \|", section("## 7. Error codes"), flags=re.M)
    assert sorted(documented) == sorted(ERROR_CODES)


@pytest.mark.parametrize("kind", sorted(LAWS))
def test_the_gain_table_gives_every_gain_and_its_default(kind):
    row = next(line for line in section("## 8. Laws").splitlines() if line.startswith(f"| `{kind}` |"))
    documented = dict(re.findall(r"`([a-z_0-9]+)` \(([^),]+)", re.split(r"(?<!\\)\|", row)[3]))
    fields = {f.name: f.default for f in dataclasses.fields(LAWS[kind].Gains)}
    assert set(documented) == set(fields)
    for name, default in fields.items():
        text = documented[name].split()[0]
        assert (default is None and text == "none") or float(text) == default, (name, text, default)


def test_the_conformance_suite_imports_nothing_of_the_project():
    allowed = set(sys.stdlib_module_names) | {"zenoh", "cryptography", "pytest", "wmr_client", "service_process",
                                               "conftest"}
    for path in sorted(CONFORMANCE.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            else:
                continue
            for name in names:
                assert name.split(".")[0] in allowed, f"{path.name} imports {name}"


def test_the_documents_test_vector_is_what_the_service_seals():
    """§5.4's vector, sealed by the project's own code (the conformance suite checks it with its own HKDF)."""
    from controller_service.protocol import ServiceKeys, SessionCipher, encode_measurement, session_key

    sealing = section("### 5.4 Sealing").split("### 5.5")[0]
    sid, key, nonce = (re.search(rf"{label}\s+`([0-9a-f]+)`", sealing).group(1)
                       for label in ("Session id", "so key", "with nonce"))
    blocks = [block.replace("\n", "") for block in re.findall(r"```\n([0-9a-f\n]+)```", sealing)]
    plaintext = encode_measurement(1, 0, (-2.0, -1.0, 0.5, 0.0), (0.0, 1.0, 0.0, 0.0, 0.0, 0.5, 0.0, -0.25))
    assert session_key(sid).hex() == key
    assert blocks == [plaintext.hex(), blocks[1]] and len(bytes.fromhex(blocks[1])) == 140
    keys = ServiceKeys("default").instance("a1b2c3d4").slot(0)
    assert SessionCipher(sid, keys).opener("meas")(bytes.fromhex(blocks[1])) == plaintext
    assert blocks[1].startswith(nonce)


def test_the_documents_proof_vector_is_what_a_client_seals():
    """§5.6's proof, opened by the project's own code (the conformance suite makes it with its own)."""
    from controller_service.checkpoints import open_proof, resume_aad
    from controller_service.protocol import ServiceKeys, encode_measurement

    vector = section("### 5.6 Checkpoint record").split("Test vector (proof)")[1]
    aad, made = (block.replace("\n", "") for block in re.findall(r"```\n([0-9a-f\n]+)```", vector))
    control = ServiceKeys("default").instance("a1b2c3d4").control
    blob = bytes(range(0x40, 0x70))
    assert resume_aad(control, blob).hex() == aad
    plaintext = encode_measurement(1, 0, (-2.0, -1.0, 0.5, 0.0), (0.0, 1.0, 0.0, 0.0, 0.0, 0.5, 0.0, -0.25))
    assert open_proof("00112233445566778899aabbccddeeff", control, blob, bytes.fromhex(made)) == [plaintext]

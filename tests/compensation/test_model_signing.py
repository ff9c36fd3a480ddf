"""Models signed by the commissioning authority (Ed25519), checked by the rig.

The checksum alone is no seal: a model with every line shifted by 5 mm and its
checksum computed again is a valid file. With `[compensation] model_key_file` set,
`rodfeed predict` and the gateway (at start and at reload) take only a model signed
with the matching private key. Keys are made as docs/cli.md says, with openssl."""

from __future__ import annotations

import asyncio
import json
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from compensation.errors import ModelFileError
from compensation.model_file import content_checksum, parse_model_text
from drivers.can.plc_frames import PlcCommand
from gateway.errors import CommandError
from tests.support.cli import lines, rodfeed
from tests.support.gateway_harness import running_system

needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None, reason="no openssl here")
QUERY = ["--height", "150", "--translation", "120", "--angle", "25"]


def key_pair(directory: Path, name: str) -> tuple[Path, Path]:
    """(private, public) PEM files, made by the commands docs/cli.md gives."""
    private, public = directory / f"{name}.pem", directory / f"{name}.pub.pem"
    for command in (
        ["openssl", "genpkey", "-algorithm", "ed25519", "-out", str(private)],
        ["openssl", "pkey", "-in", str(private), "-pubout", "-out", str(public)],
    ):
        subprocess.run(command, check=True, capture_output=True, timeout=30)
    private.chmod(0o600)
    return private, public


@pytest.fixture(scope="module")
def keys(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    if shutil.which("openssl") is None:
        pytest.skip("no openssl here")
    root = tmp_path_factory.mktemp("keys")
    a_private, a_public = key_pair(root, "authority")
    b_private, b_public = key_pair(root, "other")
    return {"private": a_private, "public": a_public, "other": b_private, "other_pub": b_public}


def config_with_key(directory: Path, key: Path | None) -> Path:
    path = directory / "rodfeed.toml"
    path.write_text("" if key is None else f'[compensation]\nmodel_key_file = "{key}"\n')
    return path


def shifted(model: Path, out: Path, dx_mm: float = 5.0) -> Path:
    """Every line's position fit moved by `dx_mm` in x, the checksum computed again:
    what someone with write access to the file can do."""
    document = json.loads(model.read_text())
    for line in document["parameters"]["lines"]:
        line["position"]["translation"][0] += dx_mm
    document.pop("content_sha256")
    document["content_sha256"] = content_checksum(document)
    out.write_text(json.dumps(document, indent=2))
    return out


@pytest.fixture
def signed(tmp_path: Path, model: Path, keys: dict[str, Path]) -> Path:
    copy = tmp_path / "signed.json"
    copy.write_bytes(model.read_bytes())
    rodfeed("sign-model", copy, "--key", keys["private"])
    return copy


def test_the_checksum_alone_lets_a_shifted_model_through(tmp_path: Path, model: Path) -> None:
    # Why signatures: without a key the rehashed model is a valid file, and it answers
    # 5 mm off (inside the workspace box, within max_correction_mm).
    honest = lines(rodfeed("predict", model, *QUERY))[0]
    forged = lines(rodfeed("predict", shifted(model, tmp_path / "forged.json"), *QUERY))[0]
    assert forged["corrected"]["x"] == pytest.approx(honest["corrected"]["x"] + 5.0, abs=1e-6)


def test_predict_refuses_a_shifted_signed_model(
    tmp_path: Path, signed: Path, keys: dict[str, Path]
) -> None:
    config = config_with_key(tmp_path, keys["public"])
    assert lines(rodfeed("predict", signed, *QUERY, "--config", config))[0]["corrected"]
    forged = shifted(signed, tmp_path / "forged.json")
    result = rodfeed("predict", forged, *QUERY, "--config", config, check=False)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1
    assert "signature: does not match the content" in result.stderr
    assert str(forged) in result.stderr
    batch = tmp_path / "q.csv"
    batch.write_text("height_mm,translation_mm,angle_deg\n150,120,25\n")
    again = rodfeed("predict", forged, "--input", batch, "--config", config, check=False)
    assert again.returncode == 2
    assert "signature" in again.stderr


@pytest.mark.parametrize(
    ("which", "expected"),
    [
        ("unsigned", "the model is not signed"),
        ("wrong key", "signed with key"),
        ("unknown scheme", "unknown scheme 'rsa-pss'"),
        ("bad value", "does not match the content"),
    ],
)
def test_predict_refuses_a_model_not_signed_with_the_key(
    tmp_path: Path, model: Path, keys: dict[str, Path], which: str, expected: str
) -> None:
    copy = tmp_path / "m.json"
    copy.write_bytes(model.read_bytes())
    if which != "unsigned":
        key = keys["other"] if which == "wrong key" else keys["private"]
        rodfeed("sign-model", copy, "--key", key)
    if which in ("unknown scheme", "bad value"):
        document = json.loads(copy.read_text())
        if which == "unknown scheme":
            document["signature"]["scheme"] = "rsa-pss"
        else:
            document["signature"]["value"] = "AAAA" + document["signature"]["value"][4:]
        copy.write_text(json.dumps(document))
    config = config_with_key(tmp_path, keys["public"])
    result = rodfeed("predict", copy, *QUERY, "--config", config, check=False)
    assert result.returncode == 2
    assert expected in result.stderr, result.stderr


def test_a_signed_model_without_a_key_set_still_works(signed: Path, model: Path) -> None:
    answer = lines(rodfeed("predict", signed, *QUERY))[0]
    assert answer["corrected"] == lines(rodfeed("predict", model, *QUERY))[0]["corrected"]


def test_sign_model_signs_in_place_and_changes_nothing_else(
    tmp_path: Path, model: Path, keys: dict[str, Path]
) -> None:
    copy = tmp_path / "m.json"
    copy.write_bytes(model.read_bytes())
    before = json.loads(copy.read_text())
    out = lines(rodfeed("sign-model", copy, "--key", keys["private"]))[0]
    after = json.loads(copy.read_text())
    assert out["model"] == str(copy)
    assert out["signature"]["scheme"] == "ed25519"
    assert after.pop("signature")["key_id"] == out["signature"]["key_id"]
    assert after == before  # the checksum included: it is not over the signature
    # Signed again with the other key: the signature is replaced, not added.
    rodfeed("sign-model", copy, "--key", keys["other"])
    from compensation.signing import VerifyKey  # noqa: PLC0415 - of this change

    verify = VerifyKey.from_pem(keys["other_pub"].read_bytes())
    parse_model_text(copy.read_text(), "m.json", verify_key=verify)
    assert [p.name for p in tmp_path.iterdir()] == ["m.json"]


def test_fit_signs_what_it_writes(tmp_path: Path, keys: dict[str, Path]) -> None:
    from compensation.teaching import format_teaching_csv  # noqa: PLC0415
    from tests.support.rig import (  # noqa: PLC0415
        make_teaching,
        rigid_error,
        shipped_rig,
    )

    _config, chain, grid = shipped_rig()
    teach = tmp_path / "teach.csv"
    teach.write_text(format_teaching_csv(make_teaching(chain, grid, rigid_error())))
    out = tmp_path / "model.json"
    fitted = lines(rodfeed("fit", teach, "--out", out, "--sign-key", keys["private"]))[0]
    assert fitted["signature"]["scheme"] == "ed25519"
    key_config = config_with_key(tmp_path, keys["public"])
    assert lines(rodfeed("predict", out, *QUERY, "--config", key_config))[0]["corrected"]


def test_sign_model_refuses_what_it_cannot_sign(
    tmp_path: Path, model: Path, keys: dict[str, Path]
) -> None:
    copy = tmp_path / "m.json"
    copy.write_bytes(model.read_bytes())
    damaged = tmp_path / "damaged.json"
    damaged.write_text(model.read_text().replace('"rows"', '"rowz"', 1))
    open_key = tmp_path / "open.pem"
    open_key.write_bytes(keys["private"].read_bytes())
    open_key.chmod(0o644)
    cases: tuple[tuple[list[str | Path], str], ...] = (
        ([copy, "--key", keys["public"]], "a public key; signing needs"),
        ([copy, "--key", open_key], "chmod 600"),
        ([copy, "--key", tmp_path / "none.pem"], "none.pem"),
        ([damaged, "--key", keys["private"]], "damaged.json"),
    )
    for args, expected in cases:
        before = {p: p.read_bytes() for p in (copy, damaged)}
        result = rodfeed("sign-model", *args, check=False)
        assert result.returncode == 2, (args, result.stderr)
        assert expected in result.stderr, result.stderr
        assert {p: p.read_bytes() for p in (copy, damaged)} == before


def test_a_private_key_as_model_key_file_is_refused(
    tmp_path: Path, signed: Path, keys: dict[str, Path]
) -> None:
    config = config_with_key(tmp_path, keys["private"])
    result = rodfeed("predict", signed, *QUERY, "--config", config, check=False)
    assert result.returncode == 2
    assert "a private key; the rig holds only the public key" in result.stderr


def test_key_files_are_told_apart(keys: dict[str, Path], tmp_path: Path) -> None:
    from compensation.signing import KeyFileError, SigningKey, VerifyKey  # noqa: PLC0415

    with pytest.raises(KeyFileError, match="a public key"):
        SigningKey.from_pem(keys["public"].read_bytes(), "pub.pem")
    with pytest.raises(KeyFileError, match="a private key"):
        VerifyKey.from_pem(keys["private"].read_bytes(), "key.pem")
    rsa = tmp_path / "rsa.pem"
    subprocess.run(
        ["openssl", "genpkey", "-algorithm", "rsa", "-pkeyopt", "rsa_keygen_bits:1024", "-out",
         str(rsa)],
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip
    with pytest.raises(KeyFileError, match="not an Ed25519 key"):
        SigningKey.from_pem(rsa.read_bytes(), "rsa.pem")
    with pytest.raises(KeyFileError, match="not a PEM"):
        VerifyKey.from_pem(b"hello", "x.pem")
    encrypted = tmp_path / "encrypted.pem"
    subprocess.run(
        ["openssl", "genpkey", "-algorithm", "ed25519", "-aes-128-cbc", "-pass", "pass:x",
         "-out", str(encrypted)],
        check=True, capture_output=True, timeout=30,
    )  # fmt: skip
    with pytest.raises(KeyFileError, match="an encrypted private key"):
        SigningKey.from_pem(encrypted.read_bytes(), "encrypted.pem")
    assert (
        SigningKey.from_pem(keys["private"].read_bytes()).id
        == VerifyKey.from_pem(keys["public"].read_bytes()).id
    )


# --- the gateway: at start, at reload, and it keeps running -----------------------------


async def gateway_run(
    tmp_path: Path, model: Path, key: Path, body: Callable[[Any], Any], extra: str = ""
) -> None:
    async with running_system(
        tmp_path,
        model=model,
        compensation_extra=f'model_key_file = "{key}"',
        extra_config=extra,
    ) as system:
        await body(system)


@pytest.mark.timeout(40)
async def test_the_gateway_refuses_a_shifted_model_at_start(
    tmp_path: Path, signed: Path, keys: dict[str, Path]
) -> None:
    forged = shifted(signed, tmp_path / "forged.json")

    async def body(system: Any) -> None:
        problem = system.gateway.model.problem
        assert problem is not None
        assert "signature: does not match" in problem
        assert await system.feed() == [0x84]
        assert system.robot.received == []
        warnings = system.events_of("model-warning")
        assert warnings
        assert "signature" in warnings[0]["message"]

    await gateway_run(tmp_path, forged, keys["public"], body)


@pytest.mark.timeout(40)
async def test_the_gateway_refuses_a_shifted_model_at_reload_and_serves_on(
    tmp_path: Path, signed: Path, keys: dict[str, Path]
) -> None:
    async def body(system: Any) -> None:
        assert system.gateway.model.problem is None
        assert await system.feed() == [0x00, 0x01, 0x02]
        shifted(signed, signed)  # the file in use, rewritten in place
        result = await system.gateway.reload()
        assert "signature: does not match" in result["model_problem"]
        assert await system.feed(PlcCommand.FEED, rod=2) == [0x84]
        assert len(system.robot.received) == 1
        # Signed again by the authority: taken at the next reload. (In a thread: the
        # gateway's loop goes on reading the sensors while the command runs; blocked for
        # that long, a loaded machine saw them stale and the feed refused, 0x81.)
        await asyncio.to_thread(rodfeed, "sign-model", signed, "--key", keys["private"])
        assert (await system.gateway.reload())["model_problem"] is None
        assert (await system.feed(PlcCommand.FEED, rod=3))[-1] == 0x02

    await gateway_run(tmp_path, signed, keys["public"], body)


@pytest.mark.timeout(40)
async def test_the_gateway_refuses_an_unsigned_model_and_a_refit(
    tmp_path: Path, model: Path, keys: dict[str, Path]
) -> None:
    async def body(system: Any) -> None:
        assert "not signed" in str(system.gateway.model.problem)
        assert await system.feed() == [0x84]
        # A refit could not be signed here: it must not replace the model in use.
        with pytest.raises(CommandError, match="cannot sign a model"):
            await system.gateway.commands.refit()

    await gateway_run(tmp_path, model, keys["public"], body)


def test_the_model_reader_checks_the_signature(signed: Path, keys: dict[str, Path]) -> None:
    from compensation.signing import VerifyKey  # noqa: PLC0415

    text = signed.read_text()
    good = VerifyKey.from_pem(keys["public"].read_bytes())
    other = VerifyKey.from_pem(keys["other_pub"].read_bytes())
    assert parse_model_text(text, "m", verify_key=good).signature is not None
    with pytest.raises(ModelFileError, match="signed with key"):
        parse_model_text(text, "m", verify_key=other)

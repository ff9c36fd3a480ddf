"""`[opcua]`: its defaults, the security a host needs, users as hashes, never passwords."""

from __future__ import annotations

from pathlib import Path

import pytest

from config import ConfigError, load_config
from drivers.passwords import hash_password

HASH = hash_password("s3cret", n=2**4)


def _load(tmp_path: Path, text: str) -> object:
    path = tmp_path / "rig.toml"
    path.write_text(text)
    return load_config(path, environ={})


def test_the_defaults_are_a_server_off_on_loopback() -> None:
    opcua = load_config(environ={}).opcua
    assert (opcua.enabled, opcua.host, opcua.port) == (False, "127.0.0.1", 4840)
    assert (opcua.cert_file, opcua.key_file, opcua.users, opcua.allow_commands) == (
        "",
        "",
        {},
        False,
    )


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "10.1.2.3", "rig-pc"])
def test_a_host_off_loopback_without_its_security_names_the_keys(tmp_path: Path, host: str) -> None:
    with pytest.raises(ConfigError) as refused:
        _load(tmp_path, f'[opcua]\nenabled = true\nhost = "{host}"\n')
    for key in ("opcua.cert_file", "opcua.key_file", "opcua.trusted_certs", "opcua.users"):
        assert key in str(refused.value)
    # With only the users missing, only they are named.
    with pytest.raises(ConfigError, match=r"needs opcua\.users$|needs opcua\.users\b") as info:
        _load(
            tmp_path,
            f'[opcua]\nenabled = true\nhost = "{host}"\ncert_file = "c.pem"\n'
            'key_file = "k.pem"\ntrusted_certs = ["clients"]\n',
        )
    assert "opcua.cert_file," not in str(info.value)


def test_off_loopback_with_its_security_loads(tmp_path: Path) -> None:
    config = _load(
        tmp_path,
        '[opcua]\nenabled = true\nhost = "0.0.0.0"\ncert_file = "c.pem"\nkey_file = "k.pem"\n'
        f'trusted_certs = ["clients"]\n[opcua.users]\noperator = "{HASH}"\n',
    )
    assert config.opcua.users == {"operator": HASH}  # type: ignore[attr-defined]


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ('[opcua]\ncert_file = "c.pem"\n', "go together"),
        ('[opcua]\nenabled = true\n[opcua.users]\nop = "' + HASH + '"\n', "encrypted channel"),
        (
            '[opcua]\nenabled = true\ncert_file = "c"\nkey_file = "k"\nallow_commands = true\n',
            "needs users",
        ),
        ('[opcua.users]\nop = "hunter2"\n', "not a password hash"),
        ('[opcua.users]\n"" = "' + HASH + '"\n', "user name"),
        ("[opcua]\nmax_message_bytes = 100\n", "max_message_bytes"),
        ("[opcua]\nmin_publishing_interval_ms = 0\n", "min_publishing_interval_ms"),
    ],
)
def test_what_cannot_be_is_refused(tmp_path: Path, text: str, says: str) -> None:
    with pytest.raises(ConfigError, match=says) as refused:
        _load(tmp_path, text)
    assert "hunter2" not in str(refused.value)

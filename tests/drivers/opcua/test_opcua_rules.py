"""The OPC UA driver's pure parts: the description's checks and types, the security a
host needs, who is admitted, and the logins' bounds."""

from __future__ import annotations

import asyncio
import math
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.opcua import OpcUaConfigError
from drivers.opcua.access import Logins, Security, Token, admit, is_loopback
from drivers.opcua.description import (
    MAX_ARGUMENT_CHARS,
    MAX_TEXT_CHARS,
    STATUS_OF,
    Answer,
    Argument,
    ArgumentProblem,
    Call,
    DataType,
    Description,
    Method,
    Quality,
    Units,
    Variable,
    check,
    fit,
    read_arguments,
    unit_id,
)
from drivers.passwords import LoginLimiter, PasswordHash, hash_password, parse_hash


async def _nothing(call: Call) -> Answer:
    return Answer(())


def test_unit_ids_are_the_unece_codes_as_part_8_numbers_them() -> None:
    assert unit_id("MMT") == 5066068  # millimetre
    assert unit_id("DD") == 17476  # degree (of angle)
    assert unit_id("C26") == 4403766  # millisecond
    assert Units("MMT", "mm", "millimetre").unit_id == 5066068
    for bad in ("", "MMTT", "m m", "°"):
        with pytest.raises(OpcUaConfigError):
            unit_id(bad)


def test_every_quality_has_a_status_code_and_only_good_is_good() -> None:
    assert set(STATUS_OF) == set(Quality)
    assert STATUS_OF[Quality.GOOD] == "Good"
    assert STATUS_OF[Quality.UNCERTAIN].startswith("Uncertain")
    bad = [q for q in Quality if q not in (Quality.GOOD, Quality.UNCERTAIN)]
    assert all(STATUS_OF[q].startswith("Bad") for q in bad)


def _description(*variables: Variable, methods: tuple[Method, ...] = ()) -> Description:
    return Description("urn:test", variables, methods)


@pytest.mark.parametrize(
    ("variables", "says"),
    [
        ((Variable(("Rig",), DataType.STRING, "x"),), "2 to 8 segments"),
        ((Variable(("Rig", "a b"), DataType.STRING, "x"),), "segments of letters"),
        ((Variable(("Rig", "A"), DataType.STRING, "x"),) * 2, "given twice"),
        (
            (
                Variable(("Rig", "A"), DataType.STRING, "x"),
                Variable(("Rig", "A", "B"), DataType.STRING, "x"),
            ),
            "both a value and an object",
        ),
        ((Variable(("Rig", "A"), DataType.DOUBLE, "x", range=(1.0, 1.0)),), "low < high"),
        ((Variable(("Rig", "A"), DataType.DOUBLE, "x", range=(0.0, math.inf)),), "finite"),
        ((Variable(("Rig", "A"), DataType.STRING, "x", range=(0.0, 1.0)),), "for numbers"),
        (
            (Variable(("Rig", "A"), DataType.DOUBLE, "x", units=Units("µm", "µm", "")),),
            "UNECE",
        ),
    ],
)
def test_a_description_a_server_cannot_show_is_refused_naming_why(
    variables: tuple[Variable, ...], says: str
) -> None:
    with pytest.raises(OpcUaConfigError, match=says):
        check(_description(*variables))


def test_methods_need_distinct_argument_names() -> None:
    twice = Method(
        ("Rig", "Feed"),
        "",
        (Argument("Rod", DataType.INT64), Argument("Rod", DataType.INT64)),
        (),
        _nothing,
    )
    with pytest.raises(OpcUaConfigError, match="distinct"):
        check(_description(Variable(("Rig", "A"), DataType.STRING, "x"), methods=(twice,)))


def test_objects_come_parents_first() -> None:
    description = _description(
        Variable(("Rig", "Sensors", "Lift", "Value"), DataType.DOUBLE, "x"),
        Variable(("Rig", "State"), DataType.STRING, "x"),
        Variable(("Rig", "Sensors", "Angle", "Value"), DataType.DOUBLE, "x"),
    )
    assert description.object_paths() == [
        ("Rig",),
        ("Rig", "Sensors"),
        ("Rig", "Sensors", "Lift"),
        ("Rig", "Sensors", "Angle"),
    ]


JSONISH = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=50),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner),
    max_leaves=8,
)
PYTHON_TYPE: dict[DataType, type] = {
    DataType.BOOLEAN: bool,
    DataType.INT64: int,
    DataType.DOUBLE: float,
    DataType.STRING: str,
}


@given(st.sampled_from(list(DataType)), JSONISH | st.integers(min_value=2**63))
def test_a_value_is_fitted_to_its_type_or_sent_as_no_value(datatype: DataType, value: Any) -> None:
    fitted, ok = fit(datatype, value)
    if fitted is not None:
        assert ok
        assert type(fitted) is PYTHON_TYPE[datatype]
        if isinstance(fitted, float):
            assert math.isfinite(fitted)
        if isinstance(fitted, str):
            assert len(fitted) <= MAX_TEXT_CHARS
    if value is None:
        assert ok


def test_fit_keeps_true_from_being_a_number_and_nan_from_being_a_value() -> None:
    assert fit(DataType.INT64, True) == (None, False)
    assert fit(DataType.DOUBLE, True) == (None, False)
    assert fit(DataType.DOUBLE, math.nan) == (None, False)
    assert fit(DataType.DOUBLE, 3) == (3.0, True)
    assert fit(DataType.STRING, "x" * (MAX_TEXT_CHARS + 5))[0] == "x" * MAX_TEXT_CHARS


FEED = Method(
    ("Rig", "Feed"),
    "",
    (Argument("Rod", DataType.INT64), Argument("Label", DataType.STRING)),
    (Argument("Ok", DataType.BOOLEAN),),
    _nothing,
)


def test_arguments_are_read_by_name_and_checked() -> None:
    assert read_arguments(FEED, [3, "a"]) == {"Rod": 3, "Label": "a"}
    missing = read_arguments(FEED, [3])
    assert isinstance(missing, ArgumentProblem)
    assert missing.status == "BadArgumentsMissing"
    extra = read_arguments(FEED, [3, "a", 4])
    assert isinstance(extra, ArgumentProblem)
    assert extra.status == "BadTooManyArguments"
    wrong = read_arguments(FEED, ["3", "a"])
    assert isinstance(wrong, ArgumentProblem)
    assert (wrong.status, wrong.index) == ("BadTypeMismatch", 0)
    flag = read_arguments(FEED, [True, "a"])
    assert isinstance(flag, ArgumentProblem)
    assert flag.index == 0
    huge = read_arguments(FEED, [3, "x" * (MAX_ARGUMENT_CHARS + 1)])
    assert isinstance(huge, ArgumentProblem)
    assert (huge.status, huge.index) == ("BadInvalidArgument", 1)


@pytest.mark.parametrize(
    ("host", "loopback"),
    [
        ("127.0.0.1", True),
        ("127.1.2.3", True),
        ("::1", True),
        ("[::1]", True),
        ("localhost", True),
        ("0.0.0.0", False),
        ("::", False),
        ("10.0.0.5", False),
        ("rig-pc.mine", False),
    ],
)
def test_loopback_is_only_this_machine(host: str, loopback: bool) -> None:
    assert is_loopback(host) is loopback


HASH = parse_hash(hash_password("s3cret", n=2**4))


def test_a_host_off_loopback_needs_certificate_key_trusted_clients_and_users() -> None:
    keys = {
        "cert_file": "opcua.cert_file",
        "key_file": "opcua.key_file",
        "trusted_certs": "opcua.trusted_certs",
        "users": "opcua.users",
    }
    with pytest.raises(OpcUaConfigError) as refused:
        Security.for_host("0.0.0.0", keys=keys)
    for key in keys.values():
        assert key in str(refused.value)
    with pytest.raises(OpcUaConfigError, match=r"opcua\.users") as refused:
        Security.for_host(
            "0.0.0.0",
            cert_file=Path("c"),
            key_file=Path("k"),
            trusted_certs=(Path("t"),),
            keys=keys,
        )
    assert "opcua.cert_file" not in str(refused.value)
    with pytest.raises(OpcUaConfigError, match="go together"):
        Security.for_host("127.0.0.1", cert_file=Path("c"))
    with pytest.raises(OpcUaConfigError, match="encrypted channel"):
        Security.for_host("127.0.0.1", users={"op": HASH})
    loopback = Security.for_host("127.0.0.1")
    assert loopback.anonymous
    assert not loopback.encrypted
    remote = Security.for_host(
        "0.0.0.0",
        cert_file=Path("c"),
        key_file=Path("k"),
        trusted_certs=(Path("t"),),
        users={"op": HASH},
    )
    assert not remote.anonymous
    assert remote.encrypted


def test_who_is_admitted() -> None:
    loopback = Security.for_host("127.0.0.1")
    remote = Security.for_host(
        "0.0.0.0",
        cert_file=Path("c"),
        key_file=Path("k"),
        trusted_certs=(Path("t"),),
        users={"op": HASH},
    )
    assert admit(loopback, Token.ANONYMOUS, encrypted=False, trusted=False) is None
    assert admit(loopback, Token.USERNAME, encrypted=True, trusted=True) is not None  # no users
    assert admit(remote, Token.ANONYMOUS, encrypted=True, trusted=True) is not None
    assert admit(remote, Token.OTHER, encrypted=True, trusted=True) is not None
    assert (
        admit(remote, Token.USERNAME, encrypted=False, trusted=False)
        == "BadSecurityModeInsufficient"
    )
    assert admit(remote, Token.USERNAME, encrypted=True, trusted=False) == "BadCertificateUntrusted"
    assert admit(remote, Token.USERNAME, encrypted=True, trusted=True) is None


def _counting_logins(limiter: LoginLimiter | None = None) -> tuple[Logins, list[str]]:
    hashed: list[str] = []
    lock = threading.Lock()

    def check(password: str, stored: PasswordHash) -> bool:
        with lock:
            hashed.append(password)
        time.sleep(0.02)
        return password == "s3cret" and stored is HASH

    logins = Logins({"op": HASH}, limiter=limiter or LoginLimiter(), check=check)
    return logins, hashed


async def test_many_logins_at_once_from_one_address_are_five_hashes() -> None:
    logins, hashed = _counting_logins()
    results = await asyncio.gather(
        *(logins.verify("10.0.0.9", "op", f"guess {i}") for i in range(40))
    )
    assert not any(results)
    assert len(hashed) == 5
    # Another address is not locked out, and the right password gets in.
    assert await logins.verify("10.0.0.8", "op", "s3cret")


async def test_an_unknown_user_costs_a_hash_and_never_logs_in() -> None:
    logins, hashed = _counting_logins()
    assert not await logins.verify("10.0.0.9", "nobody", "s3cret")
    assert hashed == ["s3cret"]


async def test_the_right_password_clears_its_address() -> None:
    logins, _ = _counting_logins(LoginLimiter(per_client=2))
    assert not await logins.verify("10.0.0.9", "op", "wrong")
    assert await logins.verify("10.0.0.9", "op", "s3cret")
    assert not await logins.verify("10.0.0.9", "op", "wrong")
    assert await logins.verify("10.0.0.9", "op", "s3cret")

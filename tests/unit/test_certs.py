"""`dronestab certs`: a CA, one key + certificate per identity, the chain verifies, the common name is the role,
private keys are 0600, and bad arguments are refused with a clear message."""

from __future__ import annotations

import datetime
import ipaddress
import stat

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import NameOID

from dronestab.certs import DEFAULT_SERVICES, CertError, identities, make_certs
from dronestab.cli import main


def _load(path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def test_every_identity_signed_by_the_ca_with_its_role_as_common_name(tmp_path) -> None:
    d = tmp_path / "certs"
    files = make_certs(d, operators=2, days=30)
    assert {f.name for f in files} >= {"ca.crt", "ca.key", "router.crt", "control.key", "operator-2.crt"}
    ca = _load(d / "ca.crt")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    expected = {"router": "router", **{s: s for s in DEFAULT_SERVICES}, "operator": "operator",
                "operator-2": "operator"}  # fmt: skip
    for name, role in expected.items():
        cert = _load(d / f"{name}.crt")
        cert.verify_directly_issued_by(ca)  # raises if the signature or issuer is wrong
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == role
        assert cert.subject.get_attributes_for_oid(NameOID.ORGANIZATIONAL_UNIT_NAME)[0].value == name
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert san.get_values_for_type(x509.DNSName) == ["localhost"]
        assert san.get_values_for_type(x509.IPAddress) == [ipaddress.ip_address("127.0.0.1")]
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        lifetime = cert.not_valid_after_utc - cert.not_valid_before_utc
        assert lifetime == datetime.timedelta(days=30)
        key = serialization.load_pem_private_key((d / f"{name}.key").read_bytes(), password=None)
        assert key.public_key().public_numbers() == cert.public_key().public_numbers()  # type: ignore[union-attr]
        assert stat.S_IMODE((d / f"{name}.key").stat().st_mode) == 0o600
    assert stat.S_IMODE((d / "ca.key").stat().st_mode) == 0o600
    assert stat.S_IMODE(d.stat().st_mode) == 0o700


def test_a_certificate_from_another_ca_does_not_verify(tmp_path) -> None:
    make_certs(tmp_path / "a", services=("control",))
    make_certs(tmp_path / "b", services=("control",))
    with pytest.raises(Exception):  # noqa: B017 - cryptography raises InvalidSignature (or ValueError)
        _load(tmp_path / "b" / "control.crt").verify_directly_issued_by(_load(tmp_path / "a" / "ca.crt"))


def test_subset_of_services_and_no_operator(tmp_path) -> None:
    make_certs(tmp_path / "c", services=("link", "control"), operators=0)
    assert sorted(p.stem for p in (tmp_path / "c").glob("*.crt")) == ["ca", "control", "link", "router"]
    assert [i.name for i in identities(("router", "link"), 1)] == ["router", "link", "operator"]


def test_bad_arguments_refused_clearly(tmp_path) -> None:
    with pytest.raises(CertError, match="unknown service role 'pilot'"):
        make_certs(tmp_path / "x", services=("pilot",))
    with pytest.raises(CertError, match="given twice"):
        identities(("link", "link"))
    with pytest.raises(CertError, match="--days must be in"):
        make_certs(tmp_path / "x", days=0)
    with pytest.raises(CertError, match="--operators must be in"):
        make_certs(tmp_path / "x", operators=-1)
    assert not (tmp_path / "x").exists()  # nothing written on bad arguments
    (tmp_path / "file").write_text("")
    with pytest.raises(CertError, match="not a folder"):
        make_certs(tmp_path / "file")


def test_non_empty_folder_needs_force(tmp_path, capsys) -> None:
    d = tmp_path / "certs"
    assert main(["certs", str(d), "--services", "link"]) == 0
    first = (d / "link.crt").read_bytes()
    assert "wrote a CA and 3 identities" in capsys.readouterr().out
    assert main(["certs", str(d)]) == 2
    assert "is not empty: pass --force" in capsys.readouterr().err
    assert (d / "link.crt").read_bytes() == first
    assert main(["certs", str(d), "--services", "link", "--force"]) == 0
    assert (d / "link.crt").read_bytes() != first

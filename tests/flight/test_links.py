"""Connection URLs: parsing, translation to MAVSDK/pymavlink, and every validation error."""

import pytest

from flight.errors import LinkError
from flight.links import api_url, parse_link


@pytest.mark.parametrize("url,kind,host,port", [
    ("udpin://0.0.0.0:14540", "udpin", "0.0.0.0", 14540),
    ("udp://:14540", "udpin", "0.0.0.0", 14540),          # MAVSDK's legacy spelling
    ("udpout://127.0.0.1:14580", "udpout", "127.0.0.1", 14580),
    ("tcp://localhost:5760", "tcpout", "localhost", 5760),
    ("tcpin://0.0.0.0:5760", "tcpin", "0.0.0.0", 5760),
    ("udpin://[::1]:14540", "udpin", "::1", 14540),
])
def test_network_urls(url, kind, host, port):
    link = parse_link(url)
    assert (link.kind, link.host, link.port) == (kind, host, port)
    # MAVSDK 4.x and pymavlink spellings of the same endpoint.
    assert link.mavsdk_url() == f"{kind}://{host}:{port}"
    device, extra = link.pymavlink_device()
    assert device.endswith(f"{host}:{port}") and extra == {}


def test_serial_url():
    link = parse_link("serial:///dev/ttyACM0:57600")
    assert (link.kind, link.device, link.baud) == ("serial", "/dev/ttyACM0", 57600)
    assert link.mavsdk_url() == "serial:///dev/ttyACM0:57600"
    assert link.pymavlink_device() == ("/dev/ttyACM0", {"baud": 57600})


def test_api_url_follows_px4_instances():
    assert api_url(0) == "udpin://127.0.0.1:14540"  # loopback unless asked otherwise
    assert api_url(3, host="0.0.0.0") == "udpin://0.0.0.0:14543"
    with pytest.raises(LinkError, match="instance"):
        api_url(-1)


@pytest.mark.parametrize("url,needle", [
    ("", "empty"),
    ("localhost:14540", "no scheme"),
    ("http://127.0.0.1:80", "unknown scheme 'http'"),
    ("udpin://0.0.0.0", "missing ':PORT'"),
    ("udpin://0.0.0.0:abc", "port 'abc' is not a number"),
    ("udpin://0.0.0.0:70000", "out of range"),
    ("udpin://0.0.0.0:0", "out of range"),
    ("udpout://0.0.0.0:14580", "needs a remote address"),
    ("tcp://bad_host!:5760", "not an IP address or host name"),
    ("serial://ttyACM0:57600", "absolute path"),
    ("serial:///dev/ttyACM0", "expected serial:///dev/DEVICE:BAUD"),
    ("serial:///dev/ttyACM0:fast", "baud rate 'fast'"),
    ("serial:///dev/ttyACM0:12", "baud rate '12'"),
])
def test_invalid_urls_name_the_url_and_the_problem(url, needle):
    with pytest.raises(LinkError) as err:
        parse_link(url)
    assert needle in str(err.value)
    if url:
        assert url in str(err.value)

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import ProtocolError, keys


def test_builders_match_design():
    assert keys.alive_key("default", 1) == "mcnd/default/1/alive"
    assert keys.link_key("default", 1, 2, "desc") == "mcnd/default/1/to/2/desc"
    assert keys.weights_key("lab-3", 7) == "mcnd/lab-3/7/weights"
    assert keys.stats_key("default", 0) == "mcnd/default/0/stats"
    assert keys.inbox_pattern("default", 2) == "mcnd/default/*/to/2/*"
    assert keys.alive_pattern("s") == "mcnd/s/*/alive"


@pytest.mark.parametrize("channel", keys.LINK_CHANNELS)
def test_link_keys_parse_back(channel):
    k = keys.link_key("s_1", 12, 3, channel)
    assert keys.parse_key(k) == keys.ParsedKey("s_1", 12, 3, channel)


@pytest.mark.parametrize("channel", keys.AGENT_CHANNELS)
def test_agent_keys_parse_back(channel):
    build = {"alive": keys.alive_key, "weights": keys.weights_key, "stats": keys.stats_key}
    assert keys.parse_key(build[channel]("x", 5)) == keys.ParsedKey("x", 5, None, channel)


@pytest.mark.parametrize(
    "key",
    [
        "mcnd/default/1/to/2",
        "mcnd/default/1/to/2/desc/extra",
        "mcnd/default/1/to/1/desc",
        "mcnd/default/1/to/2/weights",
        "mcnd/default/01/alive",
        "mcnd/default/-1/alive",
        "mcnd/default/2147483648/alive",
        "mcnd/default/*/alive",
        "mcnd/de*/1/alive",
        "mcnd//1/alive",
        "other/default/1/alive",
        "mcnd/default/1/from/2/desc",
        "mcnd/default/1/alive/",
        "",
    ],
)
def test_malformed_keys_rejected(key):
    with pytest.raises(ProtocolError):
        keys.parse_key(key)


@pytest.mark.parametrize("name", ["", "a/b", "a b", "*", "$x", "-lead", "é", "x" * 65, "a?b"])
def test_bad_swarm_names_rejected(name):
    with pytest.raises(ProtocolError):
        keys.validate_swarm(name)
    with pytest.raises(ProtocolError):
        keys.alive_key(name, 1)


def test_bad_builder_arguments_rejected():
    for bad in (-1, True, 1.0, "1", 2**31):
        with pytest.raises(ProtocolError):
            keys.alive_key("default", bad)
    with pytest.raises(ProtocolError):
        keys.link_key("default", 1, 2, "weights")
    with pytest.raises(ProtocolError):
        keys.link_key("default", 2, 2, "pose")


def test_weights_query():
    assert keys.weights_query(3, 2) == "since=3&for=2"
    assert keys.parse_weights_query("since=3&for=2") == (3, 2)
    assert keys.parse_weights_query("?for=4&since=0") == (0, 4)
    assert keys.parse_weights_query("for=4") == (0, 4)
    assert keys.parse_weights_query({"since": "5", "for": "1"}) == (5, 1)
    with pytest.raises(ProtocolError):
        keys.parse_weights_query({"since": "5"})
    for bad in (
        "",
        "since=3",
        "since=-1&for=2",
        "since=x&for=2",
        "for=2&for=3",
        "for=2&x=1",
        "for=02",
    ):
        with pytest.raises(ProtocolError):
            keys.parse_weights_query(bad)


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=60))
def test_random_keys_parse_or_raise(text):
    try:
        parsed = keys.parse_key(text)
    except ProtocolError:
        return
    assert text.startswith("mcnd/" + parsed.swarm + "/")


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=40))
def test_random_queries_parse_or_raise(text):
    try:
        since, peer = keys.parse_weights_query(text)
    except ProtocolError:
        return
    assert since >= 0 and 0 <= peer <= keys.MAX_AGENT

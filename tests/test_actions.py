import pytest

from flowdec import AtomicAction, ConfigError
from flowdec.actions import NUM_IDS, check_turn_unit, embedding_id


def test_motions():
    assert AtomicAction.FORWARD_25.forward_m == 0.25
    assert AtomicAction.FORWARD_25.turn_deg == 0.0
    assert AtomicAction.TURN_LEFT_15.turn_deg == 15.0
    assert AtomicAction.TURN_RIGHT_30.turn_deg == -30.0
    assert not AtomicAction.STOP.is_turn and AtomicAction.TURN_RIGHT_15.is_turn


def test_embedding_ids_are_unique_and_zero_is_none():
    ids = [a.embedding_id for a in AtomicAction]
    assert sorted(ids) == list(range(1, NUM_IDS))
    assert embedding_id(None) == 0
    for action in AtomicAction:
        assert AtomicAction.from_embedding_id(action.embedding_id) is action
    assert AtomicAction.from_embedding_id(0) is None
    with pytest.raises(ConfigError):
        AtomicAction.from_embedding_id(NUM_IDS)


@pytest.mark.parametrize("unit", [15, 30])
def test_turn_unit_is_a_parameter(unit):
    left = AtomicAction.turn("left", unit)
    right = AtomicAction.turn("right", unit)
    assert left.turn_deg == unit and right.turn_deg == -unit
    assert AtomicAction.from_habitat_id(2, unit) is left
    assert AtomicAction.from_habitat_id(3, unit) is right
    assert left.habitat_id == 2 and right.habitat_id == 3


def test_habitat_ids():
    assert AtomicAction.from_habitat_id(0) is AtomicAction.STOP
    assert AtomicAction.from_habitat_id(1) is AtomicAction.FORWARD_25
    assert AtomicAction.STOP.habitat_id == 0 and AtomicAction.FORWARD_25.habitat_id == 1
    with pytest.raises(ConfigError, match="0-3"):
        AtomicAction.from_habitat_id(4)


def test_bad_turn_unit_and_direction():
    with pytest.raises(ConfigError, match="turn unit"):
        check_turn_unit(45)
    with pytest.raises(ConfigError, match="direction"):
        AtomicAction.turn("up", 15)  # type: ignore[arg-type]

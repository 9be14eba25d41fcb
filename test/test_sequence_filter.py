"""SequenceFilter: duplicates, reordering, wraparound, sender restarts."""

from agonist_ros.devices.glove_wire import SEQ_MOD
from agonist_ros.devices.sequence_filter import SequenceFilter, SeqVerdict


def test_sequence_filter_drops_duplicates_and_out_of_order():
    f = SequenceFilter()
    verdicts = [f.accept(s, 0.01 * i) for i, s in enumerate([5, 6, 6, 4, 8, 7, 9])]
    assert [v.accepted for v in verdicts] == [True, True, False, False, True, False, True]
    assert verdicts[2] is SeqVerdict.DUPLICATE and verdicts[3] is SeqVerdict.OUT_OF_ORDER
    assert (f.accepted, f.duplicates, f.out_of_order, f.lost) == (4, 1, 2, 1)
    assert f.last_sequence == 9


def test_sequence_filter_wraps_around():
    f = SequenceFilter()
    seqs = [SEQ_MOD - 2, SEQ_MOD - 1, 0, 1, SEQ_MOD - 1]
    verdicts = [f.accept(s, 0.01 * i) for i, s in enumerate(seqs)]
    assert [v.accepted for v in verdicts] == [True, True, True, True, False]
    assert f.lost == 0 and f.out_of_order == 1


def test_sender_restart_after_a_gap_resyncs_at_once():
    f = SequenceFilter(restart_gap=1.0)
    for i in range(1000, 1010):
        assert f.accept(i, i * 0.01).accepted
    assert f.accept(0, 10.09 + 0.5) is SeqVerdict.OUT_OF_ORDER  # no gap yet: a stray packet
    assert f.accept(1, 10.09 + 1.0) is SeqVerdict.RESYNC
    assert f.accept(2, 11.1).accepted and f.restarts == 1 and f.last_sequence == 2


def test_sender_restart_without_a_gap_resyncs_after_consistent_packets():
    f = SequenceFilter(restart_gap=10.0, resync_count=3)
    for i in range(500, 510):
        f.accept(i, 0.0)
    assert f.accept(0, 0.01) is SeqVerdict.OUT_OF_ORDER
    assert f.accept(1, 0.02) is SeqVerdict.OUT_OF_ORDER
    assert f.accept(2, 0.03) is SeqVerdict.RESYNC
    assert f.accept(3, 0.04) is SeqVerdict.ACCEPTED
    assert f.restarts == 1


def test_isolated_late_packets_never_resync():
    f = SequenceFilter(restart_gap=10.0, resync_count=3)
    t = 0.0
    for i in range(100, 200):
        t += 0.01
        assert f.accept(i, t).accepted
        if i % 5 == 0:
            assert not f.accept(i - 3, t).accepted  # a late one
            assert not f.accept(i, t).accepted      # a duplicate
    assert f.restarts == 0 and f.out_of_order == 20 and f.duplicates == 20


def test_repeated_duplicates_never_resync():
    f = SequenceFilter(restart_gap=10.0)
    f.accept(3, 0.0)
    assert all(f.accept(3, 0.0) is SeqVerdict.DUPLICATE for _ in range(10))


def test_forget_accepts_the_next_packet_and_keeps_the_counters():
    f = SequenceFilter()
    assert [f.accept(s, 0.0).accepted for s in (100, 100, 101)] == [True, False, True]
    f.forget()                                    # e.g. another sender took the stream over
    assert f.accept(3, 0.01) is SeqVerdict.ACCEPTED
    assert (f.accepted, f.duplicates, f.restarts) == (3, 1, 0)

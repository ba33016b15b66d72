"""Stateful fuzzing of BackwardSampler / PrioritizedBackwardSampler in a TorchRL buffer.

A hypothesis state machine drives random sequences of ``extend`` / ``sample`` /
``update_tensordict_priority`` / ``dumps`` + ``loads`` / ``empty`` on a
``TensorDictReplayBuffer`` (``LazyTensorStorage`` or ``LazyMemmapStorage``,
1-D or ``ndim=2`` with 2-3 lanes) and checks every sampled row against an
oracle that the machine keeps itself: a model of the FIFO ring writes (which
record, named by its ``(episode, step)``, sits in which slot), never read back
from the buffer. The truth about predecessors comes from the records' names:
the predecessor of ``(e, s)`` is ``(e, s - 1)``, and it exists iff that record
is still stored. The samplers only see ``("next", "done")`` and, where the
machine stores them, ``("collector", "traj_ids")``.

For the prioritized sampler the machine also models Algorithm 4 exactly: the
newest |delta| of every record (0 when written), the priority of an updated
record as the sum of its and its ``k - 1`` stored predecessors' deltas, and the
maximum priority that new records get; the sum tree must hold
``(priority + eps) ** alpha`` for every written slot, after every step.
"""

from __future__ import annotations

import math
import shutil
import tempfile

import pytest
import torch
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import (
    RuleBasedStateMachine,
    initialize,
    invariant,
    rule,
)
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer

from torchrl_dqbs import BackwardSampler, PrioritizedBackwardSampler

torch.set_num_threads(1)

STEP_CODE = 1000  # action = episode * STEP_CODE + step: unique per record
EPS = 1e-6


def code(record: tuple[int, int]) -> int:
    return record[0] * STEP_CODE + record[1]


class _BufferMachine(RuleBasedStateMachine):
    PRIORITIZED = False

    # -- construction --------------------------------------------------------
    @initialize(
        data=st.data(),
        lanes=st.sampled_from([1, 1, 2, 3]),
        kind=st.sampled_from(["tensor", "tensor", "memmap"]),
        k=st.integers(2, 4),  # k=1 is the stock samplers: tests/test_sampler_contract.py
        use_traj=st.booleans(),
        vector_action=st.booleans(),
        seed=st.integers(0, 2**16),
    )
    def setup(self, data, lanes, kind, k, use_traj, vector_action, seed):
        self.lanes = lanes
        # ndim=2 buffers take chunks of >= 2 time steps (TorchRL 0.14.1 limit)
        self.min_chunk = 1 if lanes == 1 else 2
        self.T = data.draw(st.integers(self.min_chunk, 10 if lanes == 1 else 6), label="T")
        self.kind = kind
        self.k = k
        self.use_traj = use_traj
        self.vector_action = vector_action
        self.default_traj_key = data.draw(st.booleans(), label="default_traj_key")
        if self.PRIORITIZED:
            self.alpha = data.draw(st.sampled_from([0.5, 0.7, 1.0]), label="alpha")
            self.beta = data.draw(st.sampled_from([0.0, 0.4, 1.0]), label="beta")
        self.dirs: list[str] = []
        self.rb = self._make_rb(seed)
        # the oracle: FIFO ring writes, modelled independently of the buffer
        self.slots = [[None] * lanes for _ in range(self.T)]
        self.cursor = 0
        self.written = 0  # time rows written
        self.next_episode = 0
        self.open = [self._new_episode() for _ in range(lanes)]  # (episode, next step)
        # Algorithm 4 model (prioritized only)
        self.delta: dict[tuple[int, int], float] = {}
        self.raw: dict[tuple[int, int], float] = {}
        self.max_raw = None
        self.last_chain = None
        self._extend(data)  # lazy storages are allocated by the first write

    def _tmpdir(self) -> str:
        path = tempfile.mkdtemp(prefix="dqbs_fuzz_")
        self.dirs.append(path)
        return path

    def _make_rb(self, seed: int = 0) -> TensorDictReplayBuffer:
        ndim = 1 if self.lanes == 1 else 2
        capacity = self.T * self.lanes
        if self.kind == "memmap":
            storage = LazyMemmapStorage(capacity, ndim=ndim, scratch_dir=self._tmpdir())
        else:
            storage = LazyTensorStorage(capacity, ndim=ndim)
        # without trajectory ids in the data, the default traj_key is absent
        # from the storage ("where present") or switched off
        traj_key = ("collector", "traj_ids") if self.use_traj or self.default_traj_key else None
        if self.PRIORITIZED:
            sampler = PrioritizedBackwardSampler(
                capacity,
                alpha=self.alpha,
                beta=self.beta,
                eps=EPS,
                backward_steps=self.k,
                traj_key=traj_key,
            )
        else:
            sampler = BackwardSampler(backward_steps=self.k, traj_key=traj_key)
        return TensorDictReplayBuffer(
            storage=storage,
            sampler=sampler,
            dim_extend=1 if ndim == 2 else None,
            generator=torch.Generator().manual_seed(seed),
        )

    def teardown(self):
        for path in getattr(self, "dirs", []):
            shutil.rmtree(path, ignore_errors=True)

    # -- the oracle ----------------------------------------------------------
    def _new_episode(self) -> list[int]:
        self.next_episode += 1
        return [self.next_episode, 0]

    def stored(self) -> set[tuple[int, int]]:
        return {self.slots[t][lane] for t in range(self.written) for lane in range(self.lanes)}

    def can_chain(self, stored) -> bool:
        return self.k == 1 or any((e, s - 1) in stored for e, s in stored)

    def _lane_chunk(self, records, dones) -> TensorDict:
        episode = torch.tensor([r[0] for r in records])
        step = torch.tensor([r[1] for r in records])
        action = episode * STEP_CODE + step
        if self.vector_action:
            action = torch.stack([action, -action], -1)
        td = TensorDict(
            {
                "episode": episode,
                "step": step,
                "action": action,
                "observation": torch.stack([episode, step], -1).float(),
                ("next", "done"): torch.tensor(dones).unsqueeze(-1),
            },
            batch_size=[len(records)],
        )
        if self.use_traj:
            td["collector", "traj_ids"] = episode
        return td

    def _tree(self, flat: int) -> float:
        return self.rb.sampler._sum_tree[flat]

    def _expected_tree(self, record) -> float:
        return (self.raw[record] + EPS) ** self.alpha

    def _record_at(self, pos) -> tuple[int, int]:
        return self.slots[pos[0]][pos[1]]

    def _positions(self, chain) -> list[tuple[int, int]]:
        index = chain["index"]
        if self.lanes == 1:
            assert index.ndim == 1
            return [(t, 0) for t in index.tolist()]
        assert index.shape == (chain.shape[0], 2)
        return [tuple(p) for p in index.tolist()]

    def check_chain(self, chain, b: int) -> None:
        k = self.k
        stored = self.stored()
        assert chain.shape == (k * b,)
        episode, step = chain["episode"].tolist(), chain["step"].tolist()
        pos = self._positions(chain)
        action = chain["action"]
        next_action = chain["next", "action"]
        if self.vector_action:
            assert (action[:, 1] == -action[:, 0]).all()
            assert (next_action[:, 1] == -next_action[:, 0]).all()
            action, next_action = action[:, 0], next_action[:, 0]
        action, next_action = action.tolist(), next_action.tolist()
        backward_step = chain["backward_step"].tolist()
        successor_valid = chain["successor_valid"].tolist()
        restart = chain["chain_restart"].tolist()
        for row in range(k * b):
            j = row // b
            rec = (episode[row], step[row])
            assert backward_step[row] == j
            assert rec in stored, (row, rec)
            # the index field points at the slot holding that record
            assert self._record_at(pos[row]) == rec, (row, pos[row], rec)
            assert action[row] == code(rec)
            successor = (rec[0], rec[1] + 1)
            if j == 0:
                assert not restart[row]
                assert successor_valid[row] == (successor in stored), (row, rec)
                if successor_valid[row]:
                    assert next_action[row] == code(successor), (row, rec)
                continue
            # a backward row always has its true, stored successor and its action
            assert successor_valid[row]
            assert successor in stored, (row, rec)
            assert next_action[row] == code(successor), (row, rec)
            later = (episode[row - b], step[row - b])
            if restart[row]:
                # restart only where the previous row truly has no stored predecessor
                assert (later[0], later[1] - 1) not in stored, (row, later)
            else:
                assert successor == later, (row, rec, later)
        if self.PRIORITIZED:
            weight = chain["priority_weight"]
            assert weight.shape == (k * b,)
            assert torch.isfinite(weight).all()
            assert ((weight > 0) & (weight <= 1)).all(), weight
            p_min = min(self._expected_tree(r) for r in stored)
            expected = [
                (self._expected_tree((episode[r], step[r])) / p_min) ** -self.beta
                for r in range(k * b)
            ]
            torch.testing.assert_close(
                weight.double(),
                torch.tensor(expected, dtype=torch.double),
                rtol=1e-3,
                atol=1e-6,
            )

    # -- rules ---------------------------------------------------------------
    @rule(data=st.data())
    def extend(self, data):
        self._extend(data)

    def _extend(self, data):
        n = data.draw(st.integers(self.min_chunk, self.T), label="chunk")
        chunks = []
        for lane in range(self.lanes):
            # 0-1: the episode ends (done); 2: a new trajectory starts without
            # a done flag (only told apart by traj ids, so only with them)
            events = data.draw(st.lists(st.integers(0, 7), min_size=n, max_size=n), label="events")
            records, dones = [], []
            for event in events:
                episode, s = self.open[lane]
                records.append((episode, s))
                done = event <= 1 or s == STEP_CODE - 2
                dones.append(done)
                if done or (event == 2 and self.use_traj):
                    self.open[lane] = self._new_episode()
                else:
                    self.open[lane][1] += 1
            chunks.append((records, dones))
        tds = [self._lane_chunk(r, d) for r, d in chunks]
        self.rb.extend(tds[0] if self.lanes == 1 else torch.stack(tds, 0))
        if self.PRIORITIZED and self.max_raw is None:
            self.max_raw = 1.0  # the sampler's default priority before any update
        for i in range(n):
            t = (self.cursor + i) % self.T
            for lane in range(self.lanes):
                rec = chunks[lane][0][i]
                self.slots[t][lane] = rec
                self.delta[rec] = 0.0
                self.raw[rec] = self.max_raw
        self.cursor = (self.cursor + n) % self.T
        self.written = min(self.T, self.written + n)

    @rule(b=st.integers(1, 5))
    def sample(self, b):
        stored = self.stored()
        if not stored:
            with pytest.raises(RuntimeError, match="empty"):
                self.rb.sample(self.k * b)
            return
        if not self.can_chain(stored):
            with pytest.raises(ValueError, match="no stored transition has a predecessor"):
                self.rb.sample(self.k * b)
            return
        chain = self.rb.sample(self.k * b)
        self.check_chain(chain, b)
        self.last_chain = chain

    @rule(b=st.integers(1, 5), data=st.data())
    def sample_bad_batch_size(self, b, data):
        if self.k == 1 or not self.written:
            return
        r = data.draw(st.integers(1, self.k - 1))
        with pytest.raises(ValueError, match="must be a positive multiple"):
            self.rb.sample(self.k * (b - 1) + r)

    @rule(
        b=st.integers(1, 5),
        seed=st.integers(0, 2**16),
        via=st.sampled_from(["dumps", "state_dict"]),
    )
    def dumps_loads(self, b, seed, via):
        loaded = self._make_rb()
        if via == "state_dict":
            loaded.load_state_dict(self.rb.state_dict())
        else:
            if self.PRIORITIZED and not self.written:
                # TorchRL 0.14.1's PrioritizedSampler.dumps fails on an emptied
                # sampler (float(None)); see test_dumps_of_emptied_prioritized_buffer
                return
            path = self._tmpdir()
            self.rb.dumps(path)
            loaded.loads(path)
        assert len(loaded) == len(self.rb)
        if self.PRIORITIZED:
            for flat in range(self.written * self.lanes):
                assert loaded.sampler._sum_tree[flat] == self.rb.sampler._sum_tree[flat]
                assert loaded.sampler._min_tree[flat] == self.rb.sampler._min_tree[flat]
        stored = self.stored()
        if stored and self.can_chain(stored):
            self.rb.set_rng(torch.Generator().manual_seed(seed))
            loaded.set_rng(torch.Generator().manual_seed(seed))
            a, c = self.rb.sample(self.k * b), loaded.sample(self.k * b)
            assert (a["index"] == c["index"]).all()
            assert (a["next", "action"] == c["next", "action"]).all()
            assert (a["chain_restart"] == c["chain_restart"]).all()
            if self.PRIORITIZED:
                assert (a["priority_weight"] == c["priority_weight"]).all()
            self.check_chain(c, b)
        self.rb = loaded  # go on with the loaded buffer

    @rule()
    def empty(self):
        self.rb.empty()
        self.slots = [[None] * self.lanes for _ in range(self.T)]
        self.cursor = 0
        self.written = 0
        self.delta.clear()
        self.raw.clear()
        self.max_raw = None
        self.last_chain = None

    # -- invariants ------------------------------------------------------------
    def _check_tree(self):
        for t in range(self.written):
            for lane in range(self.lanes):
                flat = t * self.lanes + lane
                value = self._tree(flat)
                assert math.isfinite(value) and value > 0, (flat, value)
                expected = self._expected_tree(self.slots[t][lane])
                assert value == pytest.approx(expected, rel=1e-4), (flat, self.slots[t][lane])
                assert self.rb.sampler._min_tree[flat] == value

    @invariant()
    def storage_matches_model(self):
        if not hasattr(self, "rb"):
            return
        assert len(self.rb) == self.written * self.lanes
        if self.written:
            data = self.rb.storage._storage[: self.written]
            episode = data["episode"].reshape(self.written, self.lanes).tolist()
            step = data["step"].reshape(self.written, self.lanes).tolist()
            for t in range(self.written):
                for lane in range(self.lanes):
                    assert (episode[t][lane], step[t][lane]) == self.slots[t][lane]

    @invariant()
    def priorities_match_model(self):
        if self.PRIORITIZED and hasattr(self, "rb"):
            self._check_tree()


class UniformMachine(_BufferMachine):
    PRIORITIZED = False


class PrioritizedMachine(_BufferMachine):
    PRIORITIZED = True

    @rule(data=st.data())
    def update_priority(self, data):
        if self.last_chain is None:
            stored = self.stored()
            if not stored or not self.can_chain(stored):
                return
            self.last_chain = self.rb.sample(self.k * data.draw(st.integers(1, 5)))
        chain = self.last_chain.clone()
        pos = self._positions(chain)
        distinct = sorted(set(pos))
        # one squared TD error per slot (a chain may hold a slot twice)
        values = data.draw(
            st.lists(
                st.one_of(st.sampled_from([0.0, 1e4]), st.floats(0.0, 100.0, allow_nan=False)),
                min_size=len(distinct),
                max_size=len(distinct),
            ),
            label="td_error",
        )
        of_slot = dict(zip(distinct, values))
        chain["td_error"] = torch.tensor([of_slot[p] for p in pos], dtype=torch.float)
        self.rb.update_tensordict_priority(chain)
        # Algorithm 4: store all deltas first, then sum each over its k - 1 predecessors
        stored = self.stored()
        records = [self._record_at(p) for p in distinct]
        for p, rec in zip(distinct, records):
            self.delta[rec] = math.sqrt(float(torch.tensor(of_slot[p], dtype=torch.float)))
        for rec in records:
            total = self.delta[rec]
            for back in range(1, self.k):
                prev = (rec[0], rec[1] - back)
                if prev not in stored:
                    break
                total += self.delta[prev]
            self.raw[rec] = float(torch.tensor(total, dtype=torch.float))
            self.max_raw = max(self.max_raw, self.raw[rec])
        # priorities stay finite and positive; the next sample's weights are in (0, 1]
        self._check_tree()
        if self.can_chain(stored):
            self.check_chain(self.rb.sample(self.k), 1)


_SETTINGS = dict(
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
# 60 machines of 35 steps each: the module's slow part
TestUniformBackwardSampler = pytest.mark.slow(UniformMachine.TestCase)
TestUniformBackwardSampler.settings = settings(max_examples=60, stateful_step_count=35, **_SETTINGS)
TestPrioritizedBackwardSampler = pytest.mark.slow(PrioritizedMachine.TestCase)
TestPrioritizedBackwardSampler.settings = settings(
    max_examples=60, stateful_step_count=35, **_SETTINGS
)


# --- deterministic regressions ------------------------------------------------
#
# Each pins a bug the machine (or its mutation runs) found. Those still open
# are strict xfails: once fixed they XPASS, which fails, so the marker must
# then be removed.


def _one_predecessor_buffer(sampler, capacity):
    """capacity - 2 one-step episodes, then one of 2: only the newest slot has a predecessor."""
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(capacity),
        sampler=sampler,
        generator=torch.Generator().manual_seed(0),
    )
    episode = torch.tensor(list(range(capacity - 1)) + [capacity - 2])
    step = torch.tensor([0] * (capacity - 1) + [1])
    done = torch.ones(capacity, 1, dtype=torch.bool)
    done[capacity - 2] = False
    rb.extend(
        TensorDict(
            {
                "episode": episode,
                "step": step,
                "action": episode * STEP_CODE + step,
                ("next", "done"): done,
            },
            batch_size=[capacity],
        )
    )
    return rb


def test_exact_restart_draw_among_a_single_candidate():
    """Restart anchors drawn exactly when a single transition has a predecessor.

    HEAD (4cb8ca7): ``_draw_exact`` passed ``self._sum_tree[candidates]`` to
    ``torch.multinomial``; for one candidate the tree returns a float, and
    multinomial raised "prob_dist must be 1 or 2 dim". An intermediate rewrite
    drew ``0`` fresh anchors after the first round and looped forever here.
    """
    sampler = PrioritizedBackwardSampler(
        20, alpha=1.0, beta=0.5, eps=EPS, backward_steps=2, squared_td_error=False
    )
    rb = _one_predecessor_buffer(sampler, 20)
    # the one transition with a predecessor (slot 19) is (almost) never drawn,
    # so its restart anchor comes from the exact draw, among one candidate
    priority = torch.ones(20)
    priority[18:] = 1e-12
    rb.update_priority(torch.arange(20), priority)
    for _ in range(3):
        steps = rb.sample(2).reshape(2, 1)
        assert int(steps[1]["index"]) == 18
        assert bool(steps[1]["chain_restart"]) == (int(steps[0]["index"]) != 19)
        assert int(steps[1]["next", "action"]) == 18 * STEP_CODE + 1


def test_uniform_restart_when_predecessors_are_rare():
    """Past the rejection rounds the uniform sampler also draws exactly (and ends)."""
    rb = _one_predecessor_buffer(BackwardSampler(backward_steps=3), 2000)
    for _ in range(3):
        steps = rb.sample(3).reshape(3, 1)
        # slot 1999 is the only anchor with a predecessor, 1998 the only predecessor
        assert int(steps[1]["index"]) == 1998
        assert int(steps[2]["index"]) == 1998
        assert bool(steps[2]["chain_restart"])
        assert int(steps[2]["next", "action"]) == 1998 * STEP_CODE + 1


@pytest.mark.parametrize("prioritized", [False, True])
def test_sampling_a_never_written_buffer_says_empty(prioritized):
    """As TorchRL's own samplers do: RuntimeError('Cannot sample from an empty storage')."""
    sampler = (
        PrioritizedBackwardSampler(10, 0.6, 0.4, backward_steps=2)
        if prioritized
        else BackwardSampler(backward_steps=2)
    )
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), sampler=sampler)
    with pytest.raises(RuntimeError, match="empty"):
        rb.sample(2)


@pytest.mark.xfail(
    strict=True,
    raises=TypeError,
    reason="upstream TorchRL 0.14.1: PrioritizedSampler.dumps does float(None) on the "
    "_max_priority of an emptied sampler (the stock PrioritizedSampler fails the same way)",
)
def test_dumps_of_emptied_prioritized_buffer():
    def make():
        return TensorDictReplayBuffer(
            storage=LazyTensorStorage(8),
            sampler=PrioritizedBackwardSampler(8, 0.6, 0.4, backward_steps=2),
        )

    rb = make()
    rb.extend(
        TensorDict(
            {"action": torch.arange(8), ("next", "done"): torch.zeros(8, 1, dtype=torch.bool)},
            batch_size=[8],
        )
    )
    rb.empty()
    path = tempfile.mkdtemp(prefix="dqbs_fuzz_")
    try:
        rb.dumps(path)
        loaded = make()
        loaded.loads(path)
        assert len(loaded) == 0
    finally:
        shutil.rmtree(path, ignore_errors=True)

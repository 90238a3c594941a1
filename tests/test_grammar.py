"""The decision grammar at the token level (model_server/grammar.py): at the real Qwen3 vocabulary
(151,669 tokens, installed by `make setup` from the npm package) and at the tiny one, every walk ends in a
decision ``parse_decision`` accepts, the character automaton's fast paths equal its definition, and the
caches stay bounded."""

from __future__ import annotations

import os
import random
import re
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from transformers import AutoTokenizer

from model_server.backends.tiny_qwen import QWEN_VOCAB_ROWS, _tokenizer
from model_server.decision_schema import DecisionGrammar, GrammarState, ParsedDecision, format_decision, parse_decision
from model_server.grammar import _FORCED_RUNS_KEPT, _MASKS_KEPT, GrammarBatch, TokenGrammar, token_grammar
from services.domain import Action, Box, Target

ROOT = Path(__file__).resolve().parents[1]
QWEN3_TOKENIZER = ROOT / ".tokenizers" / "qwen3"


def _search_forced(grammar: DecisionGrammar, state: GrammarState) -> str:
    """The definition of the forced run: the characters that are the only way on, one at a time."""
    run = []
    while not grammar.is_complete(state):
        nexts = [(c, s) for c in grammar.alphabet if (s := grammar.advance(state, c)) is not None]
        if len(nexts) != 1:
            break
        char, state = nexts[0]
        run.append(char)
    return "".join(run)


def _decisions(count: int, seed: int) -> list[str]:
    rng = random.Random(seed)
    texts = []
    for _ in range(count):
        x, y = rng.choice([0, 1, 999, rng.randint(0, 999)]), rng.choice([0, 998, rng.randint(0, 999)])
        w, h = rng.choice([1, 1000 - x, rng.randint(1, 1000 - x)]), rng.choice([1000 - y, rng.randint(1, 1000 - y)])
        box = Box(x / 1000, y / 1000, w / 1000, h / 1000)
        texts.append(format_decision(rng.choice(list(Target)), box, rng.choice(list(Action))))
    return texts


def test_fast_forced_runs_digits_and_jumps_equal_the_definitions() -> None:
    grammar = DecisionGrammar()
    checked = 0
    for text in _decisions(150, seed=1):
        state: GrammarState | None = grammar.start
        for i in range(len(text) + 1):
            assert state is not None
            forced, after = grammar.forced_run(state)
            assert forced == _search_forced(grammar, state), text[:i]
            assert after == grammar.advance(state, forced), text[:i]
            if not grammar.is_complete(state) and grammar.segments[state.segment].__class__.__name__ == "_Number":
                tried = [d for d in range(10) if len(state.partial) != 1 and grammar.advance(state, str(d))]
                assert list(grammar.next_digits(state)) == tried, text[:i]
            checked += 1
            if i < len(text):
                state = grammar.advance(state, text[i])
    assert checked > 10_000


def test_the_regex_admits_every_decision_and_only_the_cross_bounds_more() -> None:
    pattern = re.compile(DecisionGrammar().regex())
    for text in _decisions(300, seed=2):
        assert pattern.fullmatch(text), text
    leaves = '{"target":"lumen","bbox":[0.900,0.000,0.200,1.000],"action":"up"}'
    assert pattern.fullmatch(leaves) and not isinstance(parse_decision(leaves), ParsedDecision)
    for bad in ('{"target":"lumen","bbox":[1.000,0.0,0.2,1.0],"action":"up"}', '{"target":"duct"', "{}"):
        assert not pattern.fullmatch(bad)


def _walk(grammar: TokenGrammar, rows: int, rng: random.Random, max_tokens: int = 64) -> GrammarBatch:
    """Random choices among the allowed tokens: the worst a model could do."""
    batch = grammar.batch([max_tokens] * rows)
    while not batch.done:
        for i, ids in enumerate(batch.masks()):
            if len(ids):
                batch.accept(i, int(ids[rng.randrange(len(ids))]))
    return batch


@pytest.fixture(scope="module")
def qwen3() -> TokenGrammar:
    if not (QWEN3_TOKENIZER / "tokenizer.json").is_file():
        pytest.fail(f"no Qwen3 tokenizer in {QWEN3_TOKENIZER}: run scripts/install-tokenizers.sh (make setup)")
    tokenizer = AutoTokenizer.from_pretrained(str(QWEN3_TOKENIZER), local_files_only=True)
    assert len(tokenizer) == 151_669
    return token_grammar(tokenizer, QWEN_VOCAB_ROWS)


@pytest.mark.timeout(120)
def test_random_walks_at_the_real_vocabulary_are_always_decisions(qwen3: TokenGrammar) -> None:
    rng = random.Random(3)
    texts = set()
    for _ in range(40):
        batch = _walk(qwen3, 8, rng)
        for row in batch.rows:
            assert row.done and not row.error and not row.cut, row.error
            text = qwen3.tokenizer.decode_str(row.tokens)
            assert isinstance(parse_decision(text), ParsedDecision), text
            texts.add(text)
    assert len(texts) == 320  # random: every one different
    # Bounded memory: the forced runs are a small fixed set, however many decisions were made.
    assert qwen3._forced_ids.cache_info().currsize < min(_FORCED_RUNS_KEPT, 2000)


@pytest.mark.timeout(120)
def test_masks_kept_per_position_equal_the_masks_computed_there(qwen3: TokenGrammar) -> None:
    """What ``known`` answers from earlier decisions is what llguidance and the filter compute afresh."""
    rng = random.Random(6)
    _walk(qwen3, 8, rng)  # other decisions first: their positions are kept
    hits = 0
    for _ in range(12):
        kept, fresh = qwen3.batch([64] * 4), qwen3.batch([64] * 4)
        while not kept.done:
            before = dict(qwen3.masks_kept)
            hits += sum(1 for row in kept.rows if not row.done and qwen3.position(row.state) in before)
            served = kept.masks()
            qwen3.forget()  # the fresh batch computes every mask
            computed = fresh.masks()
            qwen3.masks_kept.clear()
            qwen3.masks_kept.update(before)  # the kept batch goes on with what earlier decisions left
            assert [ids.tolist() for ids in served] == [ids.tolist() for ids in computed]
            for i, ids in enumerate(served):
                if len(ids):
                    token = int(ids[rng.randrange(len(ids))])
                    assert kept.accept(i, token) == fresh.accept(i, token)
        assert fresh.done and all(row.done and not row.error for row in kept.rows)
    assert hits >= 12  # every decision met at least its target's choice point as kept
    assert 0 < len(qwen3.masks_kept) <= _MASKS_KEPT


def test_a_bound_that_leaves_one_digit_forces_it(qwen3: TokenGrammar) -> None:
    """x = 0.999 leaves w = 0.001 only: the grammar forces it, no free token is spent on it."""
    batch = qwen3.batch([64])
    row = batch.rows[0]
    text = qwen3.tokenizer.decode_str(row.tokens)
    for piece in ("wall", "9", "9", "9", "5", "0", "0"):
        assert batch.masks()[0].size
        (token,) = [t for t in batch.masks()[0].tolist() if qwen3.token_text(t) == piece]
        chunk = batch.accept(0, token)
        text += qwen3.tokenizer.decode_str(chunk)
    assert text.endswith("[0.999,0.500,0.001,0."), text


def test_max_tokens_cuts_the_row_and_says_so(qwen3: TokenGrammar) -> None:
    batch = _walk(qwen3, 2, random.Random(4), max_tokens=6)
    for row in batch.rows:
        assert row.cut and row.done and len(row.tokens) == 6 and not row.error


def test_the_tiny_tokenizer_path_works_too() -> None:
    tokenizer = _tokenizer(seed=0)
    grammar = token_grammar(tokenizer, len(tokenizer))
    assert grammar.prefix_text == '{"target":"'
    for row in _walk(grammar, 4, random.Random(5)).rows:
        assert isinstance(parse_decision(str(tokenizer.decode(row.tokens))), ParsedDecision)

"""The decision grammar at the token level, for any tokenizer: llguidance computes which tokens may come next.

``TokenGrammar`` is the decision language (``DecisionGrammar.regex()``) compiled by llguidance for one
tokenizer, built once per tokenizer and shared (``token_grammar``: at Qwen3's 151,669 tokens building
the token trie takes about a second; the cache holds a few tokenizers, never more). ``GrammarBatch``
walks one batch of rows through it:

* ``masks()`` returns each live row's allowed token ids: known at the row's grammar position (a digit's
  table, or the ids computed at the same position by an earlier decision), else computed by llguidance
  for those rows in one call (its executor, rows in parallel, the GIL released);
* where the regular expression admits more than the language (w ≤ 1 − x, h ≤ 1 − y, which depend on an
  earlier number), the row's ``DecisionGrammar`` state filters the few digit tokens left: the answer
  is always in the language that ``parse_decision`` accepts;
* ``accept(row, token)`` checks the chosen token against the character automaton (the language
  itself) and returns it with the run of text the grammar then forces (the scaffold, the digits a bound
  leaves no choice about), tokenized as the tokenizer encodes it alone, which is how training feeds the
  answer: a decoder feeds the whole chunk in one forward pass.

Memory is bounded: per row its tokens and, once a mask had to be computed, one matcher (a copy of the
compiled one); the caches are the compiled grammar per tokenizer, the token ids of each forced run (a
fixed, small set: the scaffold pieces and the number tails, capped anyway), and, keyed on the grammar
position (the segment, the text inside it and only the earlier box values a later bound still needs, so
the target, the scaffold, x and the action are shared by every decision), the automaton's steps
(``step``, capped at ``_STEPS_KEPT``) and the allowed ids outside the digit tables (``known``, capped at
``_MASKS_KEPT``). A position's mask can be kept because the regular expression's segments are
independent (what it allows next depends on the segment and the text inside it only) and the bounds'
filter reads only the values the position keeps.

Why they are kept: the character automaton is Python, a few dozen calls per token, and llguidance's
mask at 151,669 tokens plus reading its bits is about 0.2 ms; on a CPU host whose forward pass runs
between two grammar steps (evicting the caches) the Python costs about four times what it costs warm;
one lookup replaces both wherever the position was seen before, and the matcher is then not needed.

A token the grammar refuses (a tokenizer whose pieces cross the bounded numbers in a way the filter
cannot see, or a broken tokenizer) ends its row with an error, which the backend reports as a format
failure: never a guess.
"""

from __future__ import annotations

import functools
import hashlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from llguidance import LLExecutor, LLMatcher, LLTokenizer

from model_server.decision_schema import DecisionGrammar, GrammarState, _Number

# Distinct tokenizers kept compiled (a server holds one base, a bench two): each is ~100 MB at 151k tokens.
_TOKENIZERS_KEPT = 4
# Forced runs per tokenizer: the grammar has a few hundred (scaffold pieces, number tails); a cap anyway.
_FORCED_RUNS_KEPT = 4096
# Steps (position, token) → (position after the token and its forced run) kept per tokenizer: ~200 bytes each.
_STEPS_KEPT = 16384
# Allowed token ids kept per grammar position outside the digit tables (the target's and the action's choice
# points, a few dozen positions in all; the largest arrays a few thousand ids): oldest dropped first.
_MASKS_KEPT = 1024


class GrammarError(RuntimeError):
    """The grammar cannot be compiled for this tokenizer (llguidance's reason)."""


@dataclass(slots=True)
class GrammarRow:
    """One request's walk through the grammar. Its llguidance matcher is made, and fed the tokens accepted
    since it last computed a mask (``pending``), only when a mask must be computed (``GrammarBatch.masks``):
    where every position is known, a decision needs no llguidance call at all; which tokens are accepted is
    the character automaton's decision (``TokenGrammar.step``) either way."""

    state: GrammarState | None
    max_tokens: int  # completion tokens allowed (the prefix counts)
    tokens: list[int] = field(default_factory=list)  # the completion: prefix, then chosen and forced tokens
    matcher: LLMatcher | None = None  # a copy of the compiled grammar's, the prefix consumed; made when needed
    pending: list[int] = field(default_factory=list)  # accepted tokens the matcher has not consumed yet
    done: bool = False
    error: str = ""
    cut: bool = False  # stopped by max_tokens before the decision was complete


class TokenGrammar:
    """The decision grammar compiled for one tokenizer.

    ``tokenizer_json`` is the tokenizer's ``tokenizer.json`` text; ``vocab_size`` the width of the model's
    logits (it may exceed the tokenizer's: the rest is never allowed); ``encode`` the tokenizer's own
    encoding of a text without special tokens (forced runs are fed as training feeds them).
    Raises ``GrammarError``."""

    def __init__(self, tokenizer_json: str, vocab_size: int, encode: Callable[[str], list[int]]) -> None:
        self.grammar = DecisionGrammar()
        self.vocab_size = vocab_size
        self._encode = encode
        try:
            self.tokenizer = LLTokenizer(tokenizer_json, n_vocab=vocab_size)
        except (ValueError, RuntimeError) as exc:
            raise GrammarError(f"llguidance cannot read this tokenizer: {exc}") from exc
        self._compiled = LLMatcher.grammar_from_regex(self.grammar.regex())
        self._template = LLMatcher(self.tokenizer, self._compiled, log_level=0)
        if self._template.is_error():
            raise GrammarError(f"the decision grammar does not compile: {self._template.get_error()}")
        self.words = (vocab_size + 31) // 32  # 32-bit words of one token mask
        self._executor = LLExecutor()
        self._forced_ids = functools.lru_cache(maxsize=_FORCED_RUNS_KEPT)(self._tokenize)
        self.step = functools.lru_cache(maxsize=_STEPS_KEPT)(self._step)
        self.token_text = functools.lru_cache(maxsize=_STEPS_KEPT)(self._token_text)
        self.digit_table = functools.lru_cache(maxsize=_STEPS_KEPT)(self._digit_table)
        self.masks_kept: dict[GrammarState, np.ndarray] = {}  # position → allowed ids (read-only), see known()
        # How many leading box values the bounds at or after each segment still read (w reads x, h reads y).
        self._values_read = [
            max(
                (
                    b.offset_of + 1
                    for b in self.grammar.segments[i:]
                    if isinstance(b, _Number) and b.offset_of is not None
                ),
                default=0,
            )
            for i in range(len(self.grammar.segments) + 1)
        ]
        # Digits are single tokens in Qwen's tokenizers (its pre-tokenizer splits numbers into digits): at a
        # digit, the allowed tokens are those of the digits the number's range allows, from this table.
        digit_ids = [self._encode(str(d)) for d in range(10)]
        self.digit_ids = tuple(ids[0] for ids in digit_ids) if all(len(ids) == 1 for ids in digit_ids) else None
        self._digit_arrays: dict[tuple[int, int], np.ndarray] = {}  # (first, last digit + 1) → their token ids
        self.prefix_text = self.grammar.forced_text(self.grammar.start)
        self.prefix_ids = self._forced_ids(self.prefix_text)
        self._start = self.grammar.advance(self.grammar.start, self.prefix_text)
        if not self._template.consume_tokens(list(self.prefix_ids)):  # rows' matchers are copies of this one
            raise GrammarError(f"the tokenizer's prefix tokens are refused: {self._template.get_error()}")

    def _tokenize(self, text: str) -> tuple[int, ...]:
        return tuple(self._encode(text))

    def batch(self, max_tokens: Sequence[int]) -> GrammarBatch:
        """A batch of ``len(max_tokens)`` rows, the forced prefix already consumed by each."""
        rows = []
        for limit in max_tokens:
            row = GrammarRow(state=self._start, max_tokens=limit, tokens=list(self.prefix_ids))
            if len(row.tokens) >= limit:  # the limit falls inside the forced prefix
                row.done, row.cut, row.tokens = True, True, row.tokens[:limit]
            rows.append(row)
        return GrammarBatch(self, rows)

    def _token_text(self, token: int) -> str:
        return self.tokenizer.decode_bytes([token]).decode("utf-8", errors="replace")

    def position(self, state: GrammarState) -> GrammarState:
        """``state`` with only the box values a bound at or after its segment reads: what a step depends on."""
        keep = self._values_read[state.segment]
        return state if len(state.values) <= keep else GrammarState(state.segment, state.partial, state.values[:keep])

    def _step(self, position: GrammarState, token: int) -> Step:
        grammar = self.grammar
        state = grammar.advance(position, self.token_text(token))
        if state is None:
            return Step(position, (), (), "the chosen token leaves the decision grammar")
        forced, after = grammar.forced_run(state)
        completed = after.values[len(position.values) :]
        return Step(
            GrammarState(after.segment, after.partial, ()), completed, self._forced_ids(forced) if forced else ()
        )

    def known(self, position: GrammarState) -> np.ndarray | None:
        """The allowed token ids at ``position`` without llguidance, where they are known: at a digit of a
        number, from the digit table; elsewhere, as computed at the same position before (the mask of the
        regular expression depends on the segment and the text inside it only, the bounds' filter on the
        box values ``position`` keeps). None: compute them (then ``keep`` them)."""
        found = self.masks_kept.get(position)
        return found if found is not None else self.digit_table(position)

    def keep(self, position: GrammarState, ids: np.ndarray) -> None:
        ids.flags.writeable = False
        while len(self.masks_kept) >= _MASKS_KEPT:
            self.masks_kept.pop(next(iter(self.masks_kept)))
        self.masks_kept[position] = ids

    def forget(self) -> None:
        """Empty what is kept per grammar position (steps, digit tables, masks): every position new again."""
        self.step.cache_clear()
        self.digit_table.cache_clear()
        self.masks_kept.clear()

    def _digit_table(self, position: GrammarState) -> np.ndarray | None:
        """At a digit of a number: the token ids of the digits its range allows (None elsewhere, or for a
        tokenizer whose digits are not single tokens: then llguidance's mask and the filter decide)."""
        grammar = self.grammar
        if self.digit_ids is None or not grammar.in_number(position) or len(position.partial) == 1:
            return None
        return self.digits(grammar.next_digits(position))

    def digits(self, digits: range) -> np.ndarray:
        """The token ids of ``digits`` (read-only, shared)."""
        key = (digits.start, digits.stop)
        found = self._digit_arrays.get(key)
        if found is None:
            assert self.digit_ids is not None
            found = np.array([self.digit_ids[d] for d in digits], dtype=np.int64)
            found.flags.writeable = False
            self._digit_arrays[key] = found
        return found


@dataclass(frozen=True, slots=True)
class Step:
    """What consuming a token does from a grammar position: where the row then stands (``after``'s segment
    and text; its values are the row's own plus ``completed``), the forced run's token ids to feed after
    the token, or why the token is refused."""

    after: GrammarState
    completed: tuple[int, ...]
    forced: tuple[int, ...]
    error: str = ""


class GrammarBatch:
    def __init__(self, grammar: TokenGrammar, rows: list[GrammarRow]) -> None:
        self.grammar = grammar
        self.rows = rows
        self._bitmask = np.zeros((len(rows), grammar.words), dtype=np.int32)
        self._pointer, self._row_bytes = self._bitmask.ctypes.data, grammar.words * 4

    @property
    def done(self) -> bool:
        return all(row.done for row in self.rows)

    def masks(self) -> list[np.ndarray]:
        """The allowed token ids of every row (empty for a row that is done), in row order: known at the row's
        position (``TokenGrammar.known``), or computed by llguidance for the rows in one call."""
        grammar = self.grammar
        positions = [grammar.position(r.state) if not r.done and r.state is not None else None for r in self.rows]
        by_table = [grammar.known(p) if p is not None else None for p in positions]
        matchers = {i: m for i, row in enumerate(self.rows) if by_table[i] is None and (m := self._caught_up(row))}
        pointer, size = self._pointer, self._row_bytes
        if len(matchers) == 1:  # one row: in this thread (handing one mask to the executor's threads costs more)
            ((i, matcher),) = matchers.items()
            matcher.unsafe_compute_mask_ptr(pointer + i * size, size)
        elif matchers:
            self.grammar._executor.unsafe_compute_mask_ptr(
                [(m, i) for i, m in matchers.items()], pointer, size, len(self.rows)
            )
        allowed: list[np.ndarray] = []
        for i, row in enumerate(self.rows):
            if row.done:
                allowed.append(np.empty(0, dtype=np.int64))
                continue
            table = by_table[i]
            if table is not None:
                allowed.append(table)
                continue
            ids = _set_bits(self._bitmask[i])
            if (matcher := matchers[i]).is_error():
                row.done, row.error = True, f"the grammar matcher failed: {matcher.get_error()}"
                ids = ids[:0]
            elif row.state is not None and self.grammar.grammar.bounded(row.state):
                ids = self._within_bounds(row.state, ids)
            if len(ids) == 0 and not row.done:
                row.done, row.error = True, "the vocabulary cannot continue the decision here"
            elif (position := positions[i]) is not None and not row.done:
                grammar.keep(position, ids)
            allowed.append(ids)
        return allowed

    def _caught_up(self, row: GrammarRow) -> LLMatcher | None:
        """The row's matcher, made if need be and fed its pending tokens; None for a row that is done (or
        that this ends: tokens the matcher refuses)."""
        if row.done:
            return None
        if row.matcher is None:
            row.matcher = self.grammar._template.deep_copy()
        if row.pending:
            tokens, row.pending = row.pending, []
            if not row.matcher.consume_tokens(tokens):
                row.done, row.error = True, f"the grammar matcher refused {tokens}: {row.matcher.get_error()}"
                return None
        return row.matcher

    def _within_bounds(self, state: GrammarState, ids: np.ndarray) -> np.ndarray:
        """The tokens of ``ids`` the language allows from ``state`` (single digits by the number's range,
        anything longer by the automaton itself)."""
        grammar, text = self.grammar.grammar, self.grammar.token_text
        digits = grammar.next_digits(state)
        kept = []
        for token in ids.tolist():
            piece = text(token)
            if len(piece) == 1 and piece.isdigit():
                if int(piece) in digits:
                    kept.append(token)
            elif grammar.advance(state, piece) is not None:
                kept.append(token)
        return np.array(kept, dtype=np.int64)

    def accept(self, index: int, token: int) -> list[int]:
        """Consume ``token`` (chosen from ``masks()[index]``) for row ``index``; returns the tokens to feed
        next: ``token`` and the forced run after it (cut at the row's ``max_tokens``)."""
        row = self.rows[index]
        chunk = [token]
        state = row.state
        step = self.grammar.step(self.grammar.position(state), token) if state is not None else None
        if state is None or step is None or step.error:
            row.state = None
            row.done, row.error = True, "the chosen token leaves the decision grammar"
        else:
            chunk += step.forced
            row.pending += chunk  # for the matcher, when a mask must be computed
            row.state = GrammarState(step.after.segment, step.after.partial, state.values + step.completed)
            if self.grammar.grammar.is_complete(row.state):
                row.done = True
        room = row.max_tokens - len(row.tokens)
        if len(chunk) > room or (len(chunk) == room and not row.done):  # the limit comes first
            chunk = chunk[:room]
            row.done, row.cut = True, not row.error
        row.tokens += chunk
        return chunk


def _set_bits(words: np.ndarray) -> np.ndarray:
    """Indices of the set bits of a little-endian bitmask of 32-bit words."""
    nonzero = np.flatnonzero(words)
    if len(nonzero) == 0:
        return np.empty(0, dtype=np.int64)
    bits = np.unpackbits(words[nonzero].view(np.uint8).reshape(-1, 4), axis=1, bitorder="little")
    rows, columns = np.nonzero(bits)
    return nonzero[rows] * 32 + columns


def token_grammar(tokenizer: object, vocab_size: int) -> TokenGrammar:
    """The decision grammar for a Hugging Face fast tokenizer (compiled once per tokenizer and vocab size).
    Raises ``GrammarError`` for a tokenizer without a ``tokenizers`` backend."""
    backend = getattr(tokenizer, "backend_tokenizer", None)
    if backend is None:
        kind = type(tokenizer).__name__
        raise GrammarError(f"{kind} has no tokenizers backend (tokenizer.json): use a fast tokenizer")
    tokenizer_json = backend.to_str()
    digest = hashlib.sha256(tokenizer_json.encode()).hexdigest()
    return _cached(digest, vocab_size, tokenizer_json, tokenizer)


_by_digest: dict[tuple[str, int], TokenGrammar] = {}


def _cached(digest: str, vocab_size: int, tokenizer_json: str, tokenizer: object) -> TokenGrammar:
    key = (digest, vocab_size)
    found = _by_digest.get(key)
    if found is None:
        encode = getattr(tokenizer, "encode")  # noqa: B009 - any HF tokenizer

        def encode_plain(text: str) -> list[int]:
            return list(encode(text, add_special_tokens=False))

        found = TokenGrammar(tokenizer_json, vocab_size, encode_plain)
        while len(_by_digest) >= _TOKENIZERS_KEPT:
            _by_digest.pop(next(iter(_by_digest)))
        _by_digest[key] = found
    return found

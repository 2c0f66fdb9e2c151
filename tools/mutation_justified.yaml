# Surviving mutants of `make mutation` (tools/mutation.py) that no test should kill, one line
# each: mutant id -> why it is equivalent or unreachable. Read by the report (docs/mutation.md).
# Mutants killed by new tests are not listed here; a re-run marks them killed.

fastread-3c432bd9aa: >-
  Equivalent in result: past the weakened check an overlong record either makes the gather of
  equal-size payloads index past the chunk (IndexError: read_bag falls back to mcap's reader) or,
  for payloads of different sizes, is sliced to the bytes there, as mcap's reader does (tried: a
  last record 3 bytes too long in a chunk without CRC gives the same 6 payloads both ways).
fastread-252aa9a7f4: >-
  Equivalent: all sizes equal own[1] exactly when they all equal own[0]; with a single message
  own[1] raises IndexError and read_bag falls back to mcap with the same result.

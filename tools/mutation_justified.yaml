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
hysteresis-558388a743: >-
  Equivalent: when lower == w[i] the assignment w[i] = lower changes nothing.
reference-39a75aafeb: >-
  Default of an example waveform (multisine tones 100 and 300 Hz) that no document states; every
  shipped config that uses it gives the frequencies explicitly. Not a physical value.
ude-e037e9533a: >-
  Default of the divergence watchdog's time (50 us, five samples at 10 us), a choice no document
  states; doubling it trips the watchdog five samples later. Not a physical value; the node
  tests that trip the watchdog set their own times.
fastread-51c245b64b: >-
  Equivalent in result: a run of equal record lengths is then found as a run of period 2 and read
  through the gather path instead of the strided view (a leftover odd record by the record
  walk): the same messages in the same order, only slower.
reader-ee57ca9881: >-
  Equivalent: the next line returns None unless every piece has the same payload size, so the
  size of the last piece is that of the first whenever it is used.
reader-b565edde8d: >-
  Equivalent in result: 12-byte Float64 payloads then take the slow decode path (same values),
  and longer ones are read by the vectorised path from their first 8 data bytes, exactly what
  cdr.decode reads from them.
reader-ab430da025: >-
  Equivalent by design: with the fast path off every file is read by mcap's iter_messages, and
  the fast path must give exactly that result (test/bag/test_fastread.py compares the two); only
  the speed changes, which bench/bags.py measures and no test does.
fastread-1da797a21c: >-
  Equivalent: the collector's count is only used as a difference (messages per chunk for
  on_chunk), so its starting value cancels.
fastread-3ba62593b9: >-
  Equivalent in result: the look-ahead window of the record walk holds 33 records instead of 32,
  which changes which runs are read by the vectorised path, not the messages returned.
fastread-6b2a7b9199: >-
  Equivalent in result, as fastread-3c432bd9aa: a record up to 18 bytes too long then passes
  the check, and either its gather indexes past the chunk (fallback to mcap) or its payload is
  sliced to the bytes there, as mcap's reader does.
fastread-b0fabfb505: >-
  Equivalent in result: a compression-name length up to 16 bytes too long then passes this
  check, and reading the records length after it fails (struct.error, or the records-fill check
  below), which read_messages' contract treats like Unsupported: read_bag falls back to mcap.
kernel-5e7a99f1a9: >-
  Equivalent: the kernel's "play operators started" flag is only tested against 0, so 2 means
  the same as 1.
plant-ef468c6195: >-
  Equivalent: __post_init__ calls reset(), which sets applied_voltage_v to 0.0 before anyone
  can read the field's default.
ude-a4c869546c: >-
  Equivalent: every element of the new state list is assigned in the loop that follows, so its
  initial values are never read.
ude-f57bedb0c2: >-
  Equivalent: the count is compared with samples_needed only right after it was incremented to
  at least 1, so a needed count of 0 trips at the same sample as 1.
writer-6b4a976897: >-
  Changes only how often the progress file is rewritten (every chance instead of every 0.5 s):
  its content, the bag and recover's result are the same; a cost, not a wrong answer, and no
  test times the writer.
fastread-2a94a48303: >-
  Equivalent in result: the test is then never true, so every channel's payloads are kept as a
  list of bytes instead of rows, and read_bag's slow decode path gives the same values.
writer-3a01a845bd: >-
  Changes only how often the writer looks at the clock for its progress file (every 512
  messages instead of 1024); the bag and the progress file's content are the same.
ude-32e88eede5: >-
  Equivalent: RATE_MIN_RAD_S is 1, and 1 ** 1 == 1 ** 2.
ude-b283109982: >-
  Equivalent: the state matrix is square, so shape[-1] == shape[0].
writer-7d8e6034b8: >-
  Equivalent: an end time of 0 means every message was logged at 0 (times are >= 0), so the
  start is 0 too and (start, end) is (0, 0) either way.
hysteresis-ed7e0917e3: >-
  Equivalent: __post_init__ calls reset(), which sets the previous input to 0.0 before any step.
kernel-bdfa1b81e6: >-
  Equivalent: the disturbance has one value per sample, so a size of 1 means a one-sample run,
  and the disturbance of the last sample acts only on the state after the last output.
writer-eeb3abee75: >-
  Equivalent: "no time yet" sentinel of a chunk's start; every real log time (< 2**64) replaces
  either value, and an empty chunk is never written.
fastread-6a79331248: >-
  Equivalent in result, as fastread-3ba62593b9: a look-ahead window of 31 records instead of 32
  changes which runs are read by the vectorised path, not the messages returned.
safety-5fe8bfa450: >-
  Default of the plant's safe voltage (0 V), which no document states as a number (the README
  names only the parameter); the fault tests set the voltage they expect.
params-71678c137e: >-
  Equivalent: a bool then goes through the numeric checks, but no bool parameter has a bound,
  and a bool is finite.
ude-e6210bb9d7: >-
  Equivalent: phi is square, so shape[-1] == shape[0].
plant-b37c8f5d0e: >-
  Equivalent: __post_init__ calls reset(), which sets step_index to 0 before any step.
ude-2c21b52091: >-
  Equivalent: __post_init__ calls reset(), which sets reference_model to 0.0 before any update.
fastread-c46ba1b68f: >-
  Equivalent in result: the search then returns period 0 (always equal), which counts as no
  period, so every record goes through the record walk and gather path: same messages, slower.
reference-0628d7a391: >-
  Default amplitude of the Triangle dataclass, which no document states; every caller
  (ReferenceParameters.build) passes its own amplitude.
simulate-bc86a252fb: >-
  Equivalent: the kernel reads and writes only the first two elements of the previous (y_m, r)
  array; a third is never touched.
ude-7ceea90331: >-
  Diagnostic value before the first sample only: update() sets unsaturated_command on every
  sample before anything reads it (fault() is called after update()).
writer-3736b1852b: >-
  Changes only when the progress file is rewritten from write() (never: chunk ends and close
  still write it); the bag and the file's content are the same.
reader-9a0459d4c9: >-
  Equivalent: 'reported' is compared with message counts of at least 16384 (progress is
  reported every 16384 messages), so -1 and 1 give the same comparisons.
fastread-86683912bc: >-
  Equivalent in result: a chunk index whose length is too short then fails at the record
  unpacking below (struct.error or the framing check), which read_messages' contract treats
  like Unsupported: read_bag falls back to mcap.
reader-e0b2089ac0: >-
  Equivalent: the total is only passed to progress as max(total, messages read), and a file
  without statistics has nothing to compare it with (0 or -1 are both below every count).
reader-1b17ece517: >-
  Equivalent by design, as reader-ab430da025: every file then goes through mcap's reader, whose
  result the fast path must equal.
reader-aecc92eee3: >-
  Equivalent, as reader-9a0459d4c9: 'reported' is compared only with counts of at least 16384.
plant-da21206ea4: >-
  Equivalent: phi is square, so shape[1] == shape[0].
writer-1e2218a589: >-
  Equivalent: "no time yet" sentinel (2**64) of the bag's start; any real log time (< 2**64)
  replaces it, and an empty bag reports 0.
reader-1fb7869943: >-
  Equivalent in outcome: without the check a file without a summary still ends in a BagError
  naming the file and its missing summary (test_a_finished_file_without_a_summary_section_is_
  refused_saying_so passes under the mutant); only the path to that error differs.

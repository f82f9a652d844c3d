# buf lint / buf breaking for the wire contract (make proto-check; CI runs it through the test suite).
# STANDARD rules; the exceptions are comment ignores on the elements themselves, each on a name released in
# urbansg.v1 that clients already use (renaming a message or field breaks them): see proto/urbansg/v1/*.proto.
version: v2
modules:
  - path: proto
lint:
  use:
    - STANDARD
  disallow_comment_ignores: false
breaking:
  use:
    - FILE

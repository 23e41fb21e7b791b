# buf module of the GACGN API (buf lint / buf breaking; `make proto-lint`).
version: v2
lint:
  use:
    - STANDARD
breaking:
  use:
    - FILE

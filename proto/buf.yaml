# buf lint with the default rules (STANDARD): `.deps/node/node_modules/.bin/buf lint proto`
version: v2
lint:
  use:
    - STANDARD
breaking:
  use:
    - FILE

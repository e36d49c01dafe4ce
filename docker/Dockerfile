# syntax=docker/dockerfile:1
# flowdepth service image: `docker build -f docker/Dockerfile -t flowdepth:0.1.0 .` from the
# repository root (see docker/README.md).
#
# Stage 1 builds the release binary with the same steps CI runs natively: scripts/setup
# (crates from crates.io, the Python virtual environment, and the ONNX Runtime library
# unpacked from the PyPI onnxruntime wheel into .deps/onnxruntime/), then cargo build.
# Stage 2 is slim Debian with the binary, the ONNX Runtime library and the models only.

ARG RUST_VERSION=1.95
ARG DEBIAN_RELEASE=bookworm

FROM rust:${RUST_VERSION}-slim-${DEBIAN_RELEASE} AS build
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
# Python 3 with venv for scripts/setup (Debian stable's current versions: pinning them would
# break the build at every security update).
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-venv python3-pip ca-certificates \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    scripts/setup \
    && cargo build --release --locked --bin flowdepth \
    && install -D -m 0755 target/release/flowdepth /out/bin/flowdepth \
    && mkdir -p /out/lib \
    && cp -a .deps/onnxruntime/libonnxruntime.so* /out/lib/

FROM debian:${DEBIAN_RELEASE}-slim AS runtime
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
ARG UID=10001
RUN groupadd --system --gid "${UID}" flowdepth \
    && useradd --system --uid "${UID}" --gid flowdepth --home-dir /opt/flowdepth --shell /usr/sbin/nologin flowdepth
WORKDIR /opt/flowdepth
COPY --from=build /out/bin/flowdepth /usr/local/bin/flowdepth
COPY --from=build /out/lib/ /opt/flowdepth/lib/
# The fusion network and its model card (models/fusion.onnx + sidecar when trained; without
# it the default fusion is classical, with a warning).
COPY models/ /opt/flowdepth/models/
ENV FLOWDEPTH_LISTEN=0.0.0.0:8080 \
    FLOWDEPTH_ONNXRUNTIME_LIB=/opt/flowdepth/lib/libonnxruntime.so \
    FLOWDEPTH_FUSION_MODEL=/opt/flowdepth/models/fusion.onnx \
    FLOWDEPTH_LOG_FORMAT=json
USER ${UID}:${UID}
EXPOSE 8080
# GET /healthz on the listening port with bash alone (the image has no curl or wget).
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["bash", "-c", "exec 3<>/dev/tcp/127.0.0.1/${FLOWDEPTH_LISTEN##*:} && printf 'GET /healthz HTTP/1.1\\r\\nHost: localhost\\r\\nConnection: close\\r\\n\\r\\n' >&3 && head -n 1 <&3 | grep -q ' 200 '"]
ENTRYPOINT ["/usr/local/bin/flowdepth", "serve"]

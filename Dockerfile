# Multi-stage image of the upose3d server. Every build step is a script that CI
# also runs (scripts/setup-ort.sh, cargo build), so the image cannot drift from
# what is tested. No Docker engine exists on the development machines.

FROM rust:1.95-bookworm AS builder
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-pip \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN PYTHON=python3 scripts/setup-ort.sh \
 && cargo build --release --locked --bin upose3d

FROM debian:bookworm-slim AS runtime
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates curl ffmpeg \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --home /var/lib/upose3d --create-home upose3d
COPY --from=builder /src/target/release/upose3d /usr/local/bin/upose3d
COPY --from=builder /src/third_party/onnxruntime/libonnxruntime.so.1.31.1 /usr/local/lib/upose3d/libonnxruntime.so.1.31.1
COPY --from=builder /src/models /opt/upose3d/models
USER upose3d
WORKDIR /var/lib/upose3d
ENV UPOSE3D_HOST=0.0.0.0 \
    UPOSE3D_PORT=8080 \
    UPOSE3D_GRPC_PORT=50051 \
    UPOSE3D_MODELS=/opt/upose3d/models \
    UPOSE3D_DATA_DIR=/var/lib/upose3d/data \
    UPOSE3D_ORT_LIB=/usr/local/lib/upose3d/libonnxruntime.so.1.31.1 \
    UPOSE3D_LOG_FORMAT=json
EXPOSE 8080 50051
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
  CMD curl -fsS http://127.0.0.1:8080/health/live || exit 1
ENTRYPOINT ["/usr/local/bin/upose3d"]
CMD ["serve"]

# The runtime image built from source, for a normal Docker setup with a registry:
#   docker build -f deploy/Dockerfile -t metahrl:latest .
#   METAHRL_IMAGE=metahrl:latest docker compose -f deploy/docker-compose.yml up -d
# Machines without a registry (like the project's CI) use deploy/build-images.sh and
# deploy/Dockerfile.local instead; both images have the same layout (user 10001, /data,
# /usr/local/bin/metahrl, libmujoco in /usr/local/lib), so the compose file runs either.

FROM rust:1.95-bookworm AS build
# libclang for bindgen (iceoryx2's and mujoco-rs' bindings), pip for scripts/setup.sh, which
# fetches MuJoCo from its PyPI wheel and checks its sha256.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libclang-dev clang python3-pip \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
# Sources only (.dockerignore keeps target/, .git and the host's .mujoco/.tools out).
COPY . .
RUN bash scripts/setup.sh
# The cargo registry and target dir as cache mounts would need BuildKit; plain layers keep this
# buildable by the legacy builder too.
RUN cargo build --release --locked --bin metahrl \
 && install -D target/release/metahrl /out/metahrl \
 && cp .mujoco/lib/libmujoco.so.*.*.* /out/

FROM debian:bookworm-slim
# Same user, directories and library placement as deploy/Dockerfile.local; see there for why.
RUN groupadd --system --gid 10001 metahrl \
 && useradd --system --uid 10001 --gid metahrl --home-dir /data --no-create-home \
      --shell /usr/sbin/nologin metahrl \
 && install -d -o metahrl -g metahrl /data /tmp/iceoryx2
COPY --from=build /out/libmujoco.so.* /usr/local/lib/
RUN ln -sf "$(cd /usr/local/lib && ls libmujoco.so.*.*.*)" /usr/local/lib/libmujoco.so && ldconfig
COPY --from=build /out/metahrl /usr/local/bin/metahrl
USER metahrl
WORKDIR /data
ENTRYPOINT ["/usr/local/bin/metahrl"]
CMD ["--help"]

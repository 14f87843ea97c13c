# pedreg binaries with the CPU libtorch they link against.
#   podman build -t pedreg:latest -f Containerfile .     (or docker build)
# The build installs libtorch with scripts/setup.sh under /opt/pedreg; the binaries carry an rpath
# to that directory, so the runtime stage copies it to the same path.
FROM docker.io/library/rust:1.95-bookworm AS build
RUN apt-get update && apt-get install -y --no-install-recommends python3 python3-venv && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
ENV PEDREG_HOME=/opt/pedreg
RUN bash scripts/setup.sh \
 && cargo build --release -p pedreg-learner -p pedreg-actor -p pedreg-deploy -p pedreg-replay -p pedreg-sim-cli \
 && mkdir -p /out \
 && cp target/release/learner target/release/actor target/release/deploy target/release/replay target/release/sim /out/

FROM docker.io/library/debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates procps libgomp1 && rm -rf /var/lib/apt/lists/*
COPY --from=build /opt/pedreg /opt/pedreg
COPY --from=build /out/ /usr/local/bin/
RUN useradd --system --home /var/lib/pedreg pedreg && mkdir -p /var/lib/pedreg && chown pedreg /var/lib/pedreg
USER pedreg
EXPOSE 50051
ENTRYPOINT []

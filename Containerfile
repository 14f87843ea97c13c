# The pedreg image, built from scratch: no base image and no registry. `scripts/build-image.sh`
# assembles its root filesystem first (the release binaries, exactly the shared libraries they load
# at the paths they load them from, libtorch included, fontconfig with one font for the plots, and a
# `pedreg` user) and then builds this file with podman:
#   scripts/build-image.sh            # build, print the size, run the smoke test
#   podman run --rm pedreg:latest learner serve --help
FROM scratch
COPY rootfs/ /
ENV PATH=/usr/local/bin HOME=/var/lib/pedreg
WORKDIR /var/lib/pedreg
USER pedreg
EXPOSE 50051
ENTRYPOINT []

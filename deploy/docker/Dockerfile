# One image for every TPSP role, built only from local files: no base image is pulled.
# deploy/build-images.sh stages the context (rootfs/ = the four release binaries, the shared
# libraries `ldd` names, the dynamic loader, /etc/{passwd,group,nsswitch.conf} and /tmp) and
# runs `docker build -t tpsp:local` on it. Build with that script, not by hand.
#
# The first word of the command picks the role's binary (there is no shell in the image):
#   docker run --rm tpsp:local coordinator --help
#   docker run --rm tpsp:local learner --coordinator http://coordinator:50061 --run-dir /runs/x
#   docker run --rm tpsp:local actor run --coordinator http://coordinator:50061 --id 0 --name actor-0
#   docker run --rm tpsp:local perturber --coordinator http://coordinator:50061 --addr 0.0.0.0:50062 \
#       --advertise http://perturber:50062 --run-dir /runs/x
#
# Run every container with `--init` (compose: `init: true`): a process that is PID 1 ignores
# SIGTERM unless it installs a handler, and the perturber does not.
FROM scratch

COPY rootfs/ /

# PATH is how the command's first word finds the binary. The three variables below are what
# `coordinator up` sets for the processes it spawns (candle's element-wise pool competes with
# ours on small machines; glibc's mmap threshold makes every fresh tensor buffer page-fault).
ENV PATH=/usr/local/bin \
    CANDLE_NUM_THREADS=1 \
    MALLOC_MMAP_THRESHOLD_=33554432 \
    MALLOC_TRIM_THRESHOLD_=4294967295

# Root, because the iceoryx2 files in the shared /dev/shm and /tmp/iceoryx2 must be writable by
# every container of a pod or compose project; all of them run as the same user.
USER 0:0
WORKDIR /runs

# SIGINT is what every role stops on gracefully: the coordinator handles only SIGINT (final
# metrics row and plots), the learner and the actors handle SIGINT and SIGTERM (iceoryx2),
# and the perturber has no handler (terminated by either, unless it is PID 1: use --init).
# docker stop, compose and containerd/CRI-O send the image's STOPSIGNAL.
STOPSIGNAL SIGINT

# Ports: coordinator gRPC 50061, perturber gRPC 50062.
EXPOSE 50061 50062

CMD ["coordinator", "--help"]

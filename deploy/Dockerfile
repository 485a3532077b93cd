# The pnp image, assembled from files staged by deploy/build-image.sh (no base image, no
# registry): the build context is deploy/.build/, which holds
#   base/      a static busybox (wget for HTTP health checks), the loader, glibc, libstdc++, libgcc_s, libtorch_cpu, libc10, libgomp, libcupti,
#              libcudart (every library `ldd target/release/pnp` lists), /etc/passwd and
#              /etc/group with the user pnp (10001), /etc/nsswitch.conf, /tmp (1777)
#   writable/  the directories pnp writes to, owned by pnp
#   app/       /usr/local/bin/pnp (the release binary with its debug sections stripped)
# Two layers so that a new binary re-sends only the small app layer.
FROM scratch
COPY base/ /
COPY --chown=10001:10001 writable/var-lib-pnp/ /var/lib/pnp/
COPY --chown=10001:10001 writable/tmp-iceoryx2/ /tmp/iceoryx2/
COPY app/ /
ENV LD_LIBRARY_PATH=/opt/pnp/lib \
    PATH=/usr/local/bin \
    HOME=/var/lib/pnp \
    RUST_BACKTRACE=1
USER 10001:10001
WORKDIR /var/lib/pnp
ENTRYPOINT ["/usr/local/bin/pnp"]
CMD ["--help"]

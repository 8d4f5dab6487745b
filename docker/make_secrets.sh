#!/bin/sh
# Makes the TLS certificates and the user/password credentials of a locked Zenoh network
# (Zenoh's own TLS and usrpwd authentication) for docker/compose.yaml and the image:
#
#   docker/make_secrets.sh [OUTDIR [MOUNT]]
#
# OUTDIR (default docker/secrets, kept out of git) receives:
#   ca.pem ca.key          a certificate authority of this stack only
#   server.pem server.key  the listeners' certificate, for the names zenoh, localhost,
#                          127.0.0.1 and those in $SITL_TLS_NAMES (space-separated,
#                          "DNS:name" or "IP:address")
#   users.txt              the accepted user:password lines (one user, "sitl", with a
#                          random password)
#   zenoh.json5            Zenoh's configuration with those, the files named as the
#                          containers see OUTDIR (at MOUNT, default /secrets)
#   zenoh-host.json5       the same with the files named as this machine sees them, for
#                          sitl remote --zenoh-config and sitl run --zenoh-config
# Existing files are kept (run it again after deleting OUTDIR to make new ones). The
# keys are readable by every user of this machine, so that the containers' own user
# reads them through the bind mount: keep OUTDIR on a machine you trust.
set -eu

here=$(cd "$(dirname "$0")" && pwd)
out=${1:-$here/secrets}
mount=${2:-/secrets}
mkdir -p "$out"
out=$(cd "$out" && pwd)
cd "$out"

if [ ! -f ca.pem ]; then
    openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days 3650 \
        -subj "/CN=sitl zenoh CA" -keyout ca.key -out ca.pem 2>/dev/null
fi
if [ ! -f server.pem ]; then
    names="DNS:zenoh,DNS:localhost,IP:127.0.0.1"
    for n in ${SITL_TLS_NAMES:-}; do names="$names,$n"; done
    openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=zenoh" \
        -keyout server.key -out server.csr 2>/dev/null
    printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\n' \
        "$names" > server.ext
    openssl x509 -req -in server.csr -CA ca.pem -CAkey ca.key -CAcreateserial -days 825 \
        -extfile server.ext -out server.pem 2>/dev/null
    rm -f server.csr server.ext ca.srl
fi
if [ ! -f users.txt ]; then
    printf 'sitl:%s\n' "$(openssl rand -hex 24)" > users.txt
fi
password=$(sed -n 's/^sitl://p' users.txt)

config() {  # config DIR: Zenoh's configuration naming the files in DIR
    cat <<EOF
{
  scouting: { multicast: { enabled: false } },
  transport: {
    link: {
      tls: {
        root_ca_certificate: "$1/ca.pem",
        listen_certificate: "$1/server.pem",
        listen_private_key: "$1/server.key",
      },
    },
    auth: {
      usrpwd: {
        user: "sitl",
        password: "$password",
        dictionary_file: "$1/users.txt",
      },
    },
  },
}
EOF
}
config "$mount" > zenoh.json5
config "$out" > zenoh-host.json5
chmod 755 "$out"
chmod 644 ./*
chmod 600 ca.key  # the containers need the certificates, never the authority's key
echo "$out: ca.pem server.pem server.key users.txt zenoh.json5 zenoh-host.json5"

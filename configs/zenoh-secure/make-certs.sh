#!/usr/bin/env sh
# Generate a private, self-signed CA and a TLS server certificate for the
# edge-predict Zenoh listener.  Nothing generated here belongs in git.
#
#   usage: configs/zenoh-secure/make-certs.sh [OUT_DIR] [SERVER_NAME ...]
#
#   OUT_DIR      where to write the files (default: configs/zenoh-secure/certs)
#   SERVER_NAME  DNS names or IPv4/IPv6 addresses the robot and mocap PCs use to
#                reach the predictor (they must appear in the connect endpoint,
#                e.g. tls/10.0.0.5:7447 needs 10.0.0.5).  Default: 127.0.0.1 localhost
#
# Output:
#   ca.pem            CA certificate: copy to every node (root_ca_certificate)
#   ca.key            CA private key: move it OFF the edge box after issuing
#   predictor.pem     server certificate (listen_certificate)
#   predictor.key     server private key (listen_private_key), mode 0600
#
# Environment: DAYS (server certificate validity, default 825),
#              CA_DAYS (CA validity, default 3650).
set -eu

OUT_DIR=${1:-configs/zenoh-secure/certs}
[ $# -gt 0 ] && shift
[ $# -eq 0 ] && set -- 127.0.0.1 localhost
DAYS=${DAYS:-825}
CA_DAYS=${CA_DAYS:-3650}

command -v openssl >/dev/null 2>&1 || { echo "make-certs.sh: openssl not found" >&2; exit 1; }

# Build the subjectAltName list: IP literals as IP:, everything else as DNS:.
SAN=""
for name in "$@"; do
    case "$name" in
        *[!0-9.]*)
            case "$name" in
                *:*) entry="IP:$name" ;;     # IPv6 literal
                *)   entry="DNS:$name" ;;
            esac ;;
        *) entry="IP:$name" ;;              # dotted IPv4 literal
    esac
    SAN="${SAN:+$SAN,}$entry"
done

umask 077
[ -d "$OUT_DIR" ] || mkdir -p -m 755 "$OUT_DIR"   # keys inside are 0600, certificates 0644
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT

# 1. CA: EC P-256 key, self-signed, may only sign certificates.
if [ -f "$OUT_DIR/ca.pem" ] && [ ! -f "$OUT_DIR/ca.key" ]; then
    # Never replace a CA the nodes already trust by accident.
    echo "make-certs.sh: $OUT_DIR/ca.pem exists but ca.key does not: put the CA key back to" \
         "issue a new server certificate, or delete ca.pem to start a new CA" >&2
    exit 1
fi
if [ ! -f "$OUT_DIR/ca.key" ]; then
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$OUT_DIR/ca.key"
    cat > "$TMP/ca.ext" <<CAEXT
basicConstraints = critical, CA:TRUE, pathlen:0
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
CAEXT
    openssl req -new -key "$OUT_DIR/ca.key" -subj "/CN=edge-predict zenoh CA" -out "$TMP/ca.csr"
    openssl x509 -req -in "$TMP/ca.csr" -signkey "$OUT_DIR/ca.key" -days "$CA_DAYS" \
        -sha256 -extfile "$TMP/ca.ext" -out "$OUT_DIR/ca.pem" 2>/dev/null
    echo "created CA: $OUT_DIR/ca.pem"
else
    echo "reusing existing CA key: $OUT_DIR/ca.key"
fi

# 2. Server certificate for the predictor's TLS listener.
openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$OUT_DIR/predictor.key"
cat > "$TMP/server.ext" <<SRVEXT
basicConstraints = critical, CA:FALSE
keyUsage = critical, digitalSignature
extendedKeyUsage = serverAuth
subjectAltName = $SAN
subjectKeyIdentifier = hash
authorityKeyIdentifier = keyid
SRVEXT
openssl req -new -key "$OUT_DIR/predictor.key" -subj "/CN=edge-predict" -out "$TMP/server.csr"
openssl x509 -req -in "$TMP/server.csr" -CA "$OUT_DIR/ca.pem" -CAkey "$OUT_DIR/ca.key" \
    -set_serial "0x$(openssl rand -hex 16)" -days "$DAYS" -sha256 \
    -extfile "$TMP/server.ext" -out "$OUT_DIR/predictor.pem" 2>/dev/null

chmod 600 "$OUT_DIR/ca.key" "$OUT_DIR/predictor.key"
chmod 644 "$OUT_DIR/ca.pem" "$OUT_DIR/predictor.pem"
openssl verify -CAfile "$OUT_DIR/ca.pem" "$OUT_DIR/predictor.pem" >/dev/null
echo "created server certificate: $OUT_DIR/predictor.pem (subjectAltName: $SAN)"
echo "keep $OUT_DIR/ca.key offline; only ca.pem goes to the mocap PC and the robot"

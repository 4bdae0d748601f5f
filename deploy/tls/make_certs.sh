#!/usr/bin/env bash
# Make a private CA and the certificates a TLS deployment of bjot needs, with openssl.
#
#   deploy/tls/make_certs.sh [OUT_DIR] [CLIENT_NAME...]
#
# OUT_DIR (default deploy/tls/out) receives:
#   ca.pem, ca.key             the CA (keep ca.key offline; every node gets ca.pem)
#   router.pem, router.key     the router's certificate (serverAuth + clientAuth, so routers can mesh)
#   <name>.pem, <name>.key     one client certificate per CLIENT_NAME, CN=<name> (for mTLS and
#                              cert_common_names in access control), e.g. m1.robot-0 m1.ap-0
# Environment:
#   ROUTER_SANS  subjectAltName of the router certificate: every name or address clients dial
#                (default: DNS:localhost,IP:127.0.0.1,DNS:router,DNS:bjot-router)
#   DAYS         validity in days (default 365)
#   FORCE=1      overwrite an existing CA (otherwise an existing ca.pem/ca.key is reused)
set -euo pipefail

OUT="${1:-$(dirname "$0")/out}"
shift || true
ROUTER_SANS="${ROUTER_SANS:-DNS:localhost,IP:127.0.0.1,DNS:router,DNS:bjot-router}"
DAYS="${DAYS:-365}"

command -v openssl >/dev/null || { echo "make_certs.sh: openssl not found" >&2; exit 2; }
mkdir -p "$OUT"
[[ -f "$OUT/.gitignore" ]] || printf "*\n" > "$OUT/.gitignore"  # keys never get committed
umask 077
cd "$OUT"

# EC P-256 keys in PKCS#8 PEM: what rustls (Zenoh's TLS) reads.
newkey() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

if [[ ! -f ca.pem || ! -f ca.key || "${FORCE:-0}" == 1 ]]; then
  newkey ca.key
  openssl req -x509 -new -key ca.key -sha256 -days "$DAYS" -subj "/CN=bjot-ca" \
    -addext "basicConstraints=critical,CA:TRUE" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -addext "subjectKeyIdentifier=hash" \
    -out ca.pem
fi

# sign NAME CN SANS EKU: a leaf key + certificate signed by the CA.
sign() {
  local name="$1" cn="$2" sans="$3" eku="$4" ext
  newkey "$name.key"
  openssl req -new -key "$name.key" -subj "/CN=$cn" -out "$name.csr"
  ext="$(mktemp)"
  {
    echo "basicConstraints=critical,CA:FALSE"
    echo "keyUsage=critical,digitalSignature,keyEncipherment"
    echo "extendedKeyUsage=$eku"
    echo "subjectKeyIdentifier=hash"
    echo "authorityKeyIdentifier=keyid,issuer"
    [[ -n "$sans" ]] && echo "subjectAltName=$sans"
  } > "$ext"
  openssl x509 -req -in "$name.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -sha256 -days "$DAYS" \
    -extfile "$ext" -out "$name.pem" 2>/dev/null
  rm -f "$name.csr" "$ext"
}

sign router bjot-router "$ROUTER_SANS" "serverAuth,clientAuth"
for client in "$@"; do
  [[ "$client" =~ ^[A-Za-z0-9._-]+$ ]] || { echo "make_certs.sh: bad client name '$client'" >&2; exit 2; }
  sign "$client" "$client" "DNS:$client" "clientAuth"
done
rm -f ca.srl
chmod 644 ./*.pem
openssl verify -CAfile ca.pem router.pem >/dev/null
echo "certificates in $(pwd): ca.pem router.pem${*:+ $*}"

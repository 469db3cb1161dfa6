#!/usr/bin/env bash
# Make the certificates of a mutual-TLS deployment with openssl (docs/deployment.md §2).
#
#   deploy/make-certs.sh ca     DIR                     DIR/ca.pem, DIR/ca.key: the lab's certificate authority
#   deploy/make-certs.sh server DIR NAME [SAN ...]      DIR/NAME.pem, DIR/NAME.key for the controller machine;
#                                                       SAN: DNS:host or IP:address (default DNS:NAME)
#   deploy/make-certs.sh client DIR NAME                DIR/NAME.pem, DIR/NAME.key for a plant machine;
#                                                       NAME is the certificate's common name, which
#                                                       access_control subjects match (cert_common_names)
#
# Keys are ECDSA P-256 in PKCS#8 PEM, readable by the owner only. server and client sign with
# DIR/ca.key. Certificates are valid for DAYS days (default 825; the CA for 3650).
set -euo pipefail

usage() { sed -n '3,11p' "$0" >&2; exit 2; }
[[ $# -ge 2 ]] || usage
kind=$1 dir=$2
shift 2
days=${DAYS:-825}
umask 077
mkdir -p "$dir"

newkey() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }
serial() { echo "0x$(openssl rand -hex 16)"; }

sign() {   # sign NAME SUBJECT EXTENSIONS: a CSR for DIR/NAME.key, signed by the CA
    local name=$1 subject=$2 extensions=$3
    [[ -f $dir/ca.pem && -f $dir/ca.key ]] || { echo "make-certs.sh: $dir/ca.pem or $dir/ca.key: missing, expected 'make-certs.sh ca $dir' first" >&2; exit 2; }
    newkey "$dir/$name.key"
    openssl req -new -key "$dir/$name.key" -subj "$subject" -out "$dir/$name.csr"
    openssl x509 -req -in "$dir/$name.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" -set_serial "$(serial)" \
        -days "$days" -sha256 -extfile <(printf '%b' "$extensions") -out "$dir/$name.pem" 2>/dev/null
    rm -f "$dir/$name.csr"
    chmod 644 "$dir/$name.pem"
    echo "$dir/$name.pem"
}

case $kind in
    ca)
        [[ $# -eq 0 ]] || usage
        newkey "$dir/ca.key"
        openssl req -x509 -new -key "$dir/ca.key" -subj "/CN=wmr-cosim CA $(basename "$(realpath "$dir")")" \
            -days "${DAYS:-3650}" -sha256 -set_serial "$(serial)" \
            -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
            -addext "keyUsage=critical,keyCertSign,cRLSign" -out "$dir/ca.pem"
        chmod 644 "$dir/ca.pem"
        echo "$dir/ca.pem"
        ;;
    server)
        [[ $# -ge 1 ]] || usage
        name=$1
        shift
        sans=("$@")
        [[ ${#sans[@]} -gt 0 ]] || sans=("DNS:$name")
        san=$(IFS=,; echo "${sans[*]}")
        sign "$name" "/CN=$name" "basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth\nsubjectAltName=$san\n"
        ;;
    client)
        [[ $# -eq 1 ]] || usage
        name=$1
        sign "$name" "/CN=$name" "basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=clientAuth\nsubjectAltName=DNS:$name\n"
        ;;
    *) usage ;;
esac

#!/usr/bin/env bash
# Make the certificates of a mutual-TLS deployment with openssl (docs/deployment.md §2).
#
# Each machine makes its own key; only requests and certificates travel:
#   deploy/make-certs.sh ca   DIR                   DIR/ca.pem, DIR/ca.key: the lab's certificate authority
#                                                   (on the CA machine, which is not the controller)
#   deploy/make-certs.sh csr  DIR NAME              DIR/NAME.key (stays on this machine) and DIR/NAME.csr, the
#                                                   request to carry to the CA machine; NAME is the common name
#   deploy/make-certs.sh sign DIR FILE.csr [SAN ...]  on the CA machine: DIR/NAME.pem (NAME: FILE's name), signed
#                                                   with DIR/ca.key; without SAN a plant machine's (client)
#                                                   certificate, with SAN (DNS:host, IP:address) the controller's
#                                                   (server) certificate for the names the plant machines connect to
# Or, on one machine holding the CA (a test lab), key and certificate at once:
#   deploy/make-certs.sh server DIR NAME [SAN ...]  DIR/NAME.pem, DIR/NAME.key (default SAN: DNS:NAME)
#   deploy/make-certs.sh client DIR NAME            DIR/NAME.pem, DIR/NAME.key
#
# A client certificate's common name is what access_control subjects match (cert_common_names).
# Keys are ECDSA P-256 in PKCS#8 PEM, readable by the owner only. Certificates are valid for
# DAYS days (default 825; the CA for 3650). csr and sign print the SHA-256 of the request's public
# key: the same on both machines means the CA signs the request the plant machine made.
set -euo pipefail

usage() { sed -n '4,15p' "$0" >&2; exit 2; }
fail() { echo "make-certs.sh: $*" >&2; exit 2; }
[[ $# -ge 2 ]] || usage
kind=$1 dir=$2
shift 2
days=${DAYS:-825}
umask 077
mkdir -p "$dir"

newkey() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }
serial() { echo "0x$(openssl rand -hex 16)"; }
fingerprint() { openssl req -in "$1" -noout -pubkey | openssl pkey -pubin -outform DER | openssl dgst -sha256 -r | cut -d' ' -f1; }

request() {   # request NAME: DIR/NAME.key and DIR/NAME.csr for the common name NAME
    local name=$1
    [[ ! -e $dir/$name.key ]] || fail "$dir/$name.key: exists, expected no key of that name (remove it to make a new one)"
    newkey "$dir/$name.key"
    openssl req -new -key "$dir/$name.key" -subj "/CN=$name" -out "$dir/$name.csr"
    chmod 644 "$dir/$name.csr"
}

extensions() {   # extensions NAME [SAN ...]: a client certificate's without SAN, a server's with
    local name=$1
    shift
    if [[ $# -eq 0 ]]; then
        printf 'basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=clientAuth\nsubjectAltName=DNS:%s\n' "$name"
    else
        printf 'basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth\nsubjectAltName=%s\n' "$(IFS=,; echo "$*")"
    fi
}

sign() {   # sign CSR NAME [SAN ...]: DIR/NAME.pem from CSR, signed by the CA in DIR
    local csr=$1 name=$2
    shift 2
    [[ -f $dir/ca.pem && -f $dir/ca.key ]] || fail "$dir/ca.pem or $dir/ca.key: missing, expected 'make-certs.sh ca $dir' first (on the CA machine)"
    openssl x509 -req -in "$csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" -set_serial "$(serial)" \
        -days "$days" -sha256 -extfile <(extensions "$name" "$@") -out "$dir/$name.pem" 2>/dev/null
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
    csr)
        [[ $# -eq 1 ]] || usage
        request "$1"
        echo "$dir/$1.csr (public key sha256 $(fingerprint "$dir/$1.csr")); $dir/$1.key stays here"
        ;;
    sign)
        [[ $# -ge 1 ]] || usage
        csr=$1
        shift
        [[ $csr == *.csr && -f $csr ]] || fail "$csr: not a file named NAME.csr, expected the request 'make-certs.sh csr DIR NAME' made"
        name=$(basename "$csr" .csr)
        openssl req -in "$csr" -noout -verify 2>/dev/null || fail "$csr: not a certificate request signed by its own key"
        subject=$(openssl req -in "$csr" -noout -subject -nameopt multiline | sed -n 's/^ *commonName *= *//p')
        [[ $subject == "$name" ]] || fail "$csr: its common name is '$subject', expected '$name' (the file's name)"
        echo "signing $csr: CN=$name, public key sha256 $(fingerprint "$csr")" >&2
        sign "$csr" "$name" "$@"
        ;;
    server)
        [[ $# -ge 1 ]] || usage
        name=$1
        shift
        sans=("$@")
        [[ ${#sans[@]} -gt 0 ]] || sans=("DNS:$name")
        request "$name"
        sign "$dir/$name.csr" "$name" "${sans[@]}"
        rm -f "$dir/$name.csr"
        ;;
    client)
        [[ $# -eq 1 ]] || usage
        request "$1"
        sign "$dir/$1.csr" "$1"
        rm -f "$dir/$1.csr"
        ;;
    *) usage ;;
esac

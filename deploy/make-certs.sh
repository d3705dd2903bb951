#!/usr/bin/env bash
# Make a fleet's certificate authority and one certificate per role for zenoh's mutual TLS
# (docs/security.md). Needs only bash and openssl (1.1.1 or 3.x).
#
# Usage: deploy/make-certs.sh [-o DIR] [--cars N] [--router-host HOST]... [--days D]
#                             [--renew ROLE]...
#   -o DIR             where the CA and the certificates go (default ./certs)
#   --cars N           cars 0..N-1 get carN-controller and carN-adapter (default 2)
#   --router-host H    a DNS name or IP address the router is reached at (repeatable); the
#                      router's certificate lists them as subjectAltName (default: localhost,
#                      127.0.0.1, which only serve a bench test on one machine)
#   --days D           validity of new certificates in days (default 825; the CA gets 10 years)
#   --renew ROLE       make ROLE's key and certificate again (repeatable; "router" after the
#                      router's addresses changed)
#
# Roles (= the certificates' common names, which the access control in the generated zenoh
# configurations matches): router, coordinator, world, recorder, operator, and for each car N
# carN-controller and carN-adapter.
#
# Running it again keeps the CA and every existing certificate and adds what is missing: raise
# --cars to add a car; add a router address with --router-host ... --renew router.
# Writes DIR/ca.crt (give it to every machine), DIR/ca.key (keep it offline: whoever has it
# can mint any role), and DIR/ROLE.key + DIR/ROLE.crt per role (private keys mode 0600).
set -euo pipefail

usage() {
    sed -n '2,24p' "$0" | sed 's/^# \{0,1\}//' >&2
    exit 2
}

OUT=./certs
CARS=2
DAYS=825
CA_DAYS=3650
HOSTS=()
RENEW=()
while [ $# -gt 0 ]; do
    case $1 in
        -o | --out) OUT=${2:?}; shift 2 ;;
        --cars) CARS=${2:?}; shift 2 ;;
        --router-host) HOSTS+=("${2:?}"); shift 2 ;;
        --days) DAYS=${2:?}; shift 2 ;;
        --renew) RENEW+=("${2:?}"); shift 2 ;;
        -h | --help) usage ;;
        *) echo "make-certs: unknown argument '$1'" >&2; usage ;;
    esac
done
case $CARS in '' | *[!0-9]*) echo "make-certs: --cars must be a number, got '$CARS'" >&2; exit 2 ;; esac
case $DAYS in '' | *[!0-9]* | 0) echo "make-certs: --days must be a positive number, got '$DAYS'" >&2; exit 2 ;; esac
command -v openssl >/dev/null || { echo "make-certs: openssl is not installed (apt-get install openssl)" >&2; exit 1; }
if [ ${#HOSTS[@]} -eq 0 ]; then
    HOSTS=(localhost 127.0.0.1)
fi

ROLES=(router coordinator world recorder operator)
for ((i = 0; i < CARS; i++)); do
    ROLES+=("car$i-controller" "car$i-adapter")
done
for r in "${RENEW[@]}"; do
    found=0
    for known in "${ROLES[@]}"; do [ "$r" = "$known" ] && found=1; done
    [ $found = 1 ] || { echo "make-certs: --renew $r: not a role (${ROLES[*]})" >&2; exit 2; }
done

umask 077
mkdir -p "$OUT"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

new_key() { # new_key FILE: an EC P-256 private key (PKCS#8), mode 0600
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null
    chmod 600 "$1"
}

if [ -f "$OUT/ca.key" ] && [ -f "$OUT/ca.crt" ]; then
    echo "make-certs: using the CA in $OUT/ca.crt" >&2
elif [ -f "$OUT/ca.key" ] || [ -f "$OUT/ca.crt" ]; then
    echo "make-certs: $OUT has only one of ca.key and ca.crt; restore the other or remove both" >&2
    exit 1
else
    new_key "$OUT/ca.key"
    cat >"$tmp/ca.cnf" <<EOF
[req]
distinguished_name = dn
prompt = no
x509_extensions = ext
[dn]
CN = carpush fleet CA
[ext]
basicConstraints = critical, CA:TRUE, pathlen:0
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
EOF
    openssl req -new -x509 -key "$OUT/ca.key" -config "$tmp/ca.cnf" -days "$CA_DAYS" \
        -sha256 -out "$OUT/ca.crt"
    chmod 644 "$OUT/ca.crt"
    echo "make-certs: new CA $OUT/ca.crt (keep $OUT/ca.key offline)" >&2
fi

san_of_router() {
    local san="" h
    for h in "${HOSTS[@]}"; do
        if [[ $h =~ ^[0-9.]+$ || $h == *:* ]]; then san+="IP:$h,"; else san+="DNS:$h,"; fi
    done
    echo "${san%,}"
}

made=0
for role in "${ROLES[@]}"; do
    renew=0
    for r in "${RENEW[@]}"; do [ "$r" = "$role" ] && renew=1; done
    if [ $renew = 0 ] && [ -f "$OUT/$role.key" ] && [ -f "$OUT/$role.crt" ]; then
        continue
    fi
    if [ "$role" = router ]; then
        # the router also dials other routers (serverAuth + clientAuth)
        san=$(san_of_router)
        eku="serverAuth, clientAuth"
    else
        san="DNS:$role"
        eku="clientAuth"
    fi
    cat >"$tmp/$role.cnf" <<EOF
[ext]
basicConstraints = critical, CA:FALSE
keyUsage = critical, digitalSignature
extendedKeyUsage = $eku
subjectAltName = $san
subjectKeyIdentifier = hash
authorityKeyIdentifier = keyid
EOF
    new_key "$tmp/$role.key"
    openssl req -new -key "$tmp/$role.key" -subj "/CN=$role" -out "$tmp/$role.csr"
    openssl x509 -req -in "$tmp/$role.csr" -CA "$OUT/ca.crt" -CAkey "$OUT/ca.key" \
        -CAcreateserial -CAserial "$OUT/ca.srl" -days "$DAYS" -sha256 \
        -extfile "$tmp/$role.cnf" -extensions ext -out "$tmp/$role.crt" 2>/dev/null
    chmod 644 "$tmp/$role.crt"
    mv -f "$tmp/$role.key" "$OUT/$role.key"
    mv -f "$tmp/$role.crt" "$OUT/$role.crt"
    made=$((made + 1))
    if [ "$role" = router ]; then
        echo "make-certs: $role ($san)" >&2
    else
        echo "make-certs: $role" >&2
    fi
done
echo "make-certs: $made new certificate(s) in $OUT; roles: ${ROLES[*]}" >&2

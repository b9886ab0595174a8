#!/bin/sh
# Make the lab's certificate authority and one certificate per machine role, for Zenoh mutual TLS.
#
#   deploy/make-certs.sh [-d DIR] [-s SAN,...] [-D DAYS] [ROLE ...]
#
#   -d DIR   where to write (default: ./certs). DIR/ca.pem + DIR/ca.key are made once and
#            reused on later runs (so adding a robot later keeps the old certificates valid).
#   -s SANs  comma-separated names and addresses the ROUTER is reached at, as written in the
#            clients' `tls/HOST:PORT` endpoint (default: localhost,127.0.0.1). Clients verify
#            the router's certificate against HOST.
#   -D DAYS  validity of the role certificates (default 825).
#   ROLE     common names to certify (default: router planner tracker recorder operator
#            bridge-r1 bridge-r2 bridge-r3; never `sim`, which only the loopback lab uses: name
#            it to get it). The router's ACL (`covfleet acl`) maps roles to permissions by exactly
#            these CNs. Prefer `covfleet certs --config LAB.toml`: it takes the roles (one
#            bridge-<id> per robot) and the router's names from the lab file.
#
# Writes DIR/<role>.pem (certificate) and DIR/<role>.key (private key, mode 0640) per role.
# Copy ca.pem plus one role's .pem/.key to that role's machine; ca.key stays on the machine
# that made it (keep it offline: whoever holds it can mint a "planner").
set -eu

dir=certs
sans="localhost,127.0.0.1"
days=825
while getopts "d:s:D:h" opt; do
    case "$opt" in
        d) dir=$OPTARG ;;
        s) sans=$OPTARG ;;
        D) days=$OPTARG ;;
        h) sed -n '2,20p' "$0"; exit 0 ;;
        *) echo "usage: $0 [-d DIR] [-s SAN,...] [-D DAYS] [ROLE ...]" >&2; exit 2 ;;
    esac
done
shift $((OPTIND - 1))
[ $# -gt 0 ] || set -- router planner tracker recorder operator bridge-r1 bridge-r2 bridge-r3

command -v openssl >/dev/null 2>&1 || { echo "make-certs: openssl is not installed" >&2; exit 1; }
for role in "$@"; do
    case "$role" in
        *[!A-Za-z0-9_-]*|"") echo "make-certs: role '$role' must be 1-64 of A-Z a-z 0-9 _ -" >&2; exit 2 ;;
    esac
done

mkdir -p "$dir"
umask 027
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

if [ ! -f "$dir/ca.pem" ] || [ ! -f "$dir/ca.key" ]; then
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$dir/ca.key" 2>/dev/null
    openssl req -x509 -new -key "$dir/ca.key" -sha256 -days 3650 -subj "/O=covfleet/CN=covfleet lab CA" \
        -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -out "$dir/ca.pem"
    chmod 0644 "$dir/ca.pem"
    echo "make-certs: new CA $dir/ca.pem"
fi

# subjectAltName of the router: every HOST a client may write in tls/HOST:PORT
router_san=""
oldifs=$IFS; IFS=,
for s in $sans; do
    case "$s" in
        *[!0-9.]*) case "$s" in *:*) entry="IP:$s" ;; *) entry="DNS:$s" ;; esac ;;
        *) entry="IP:$s" ;;
    esac
    router_san="${router_san:+$router_san,}$entry"
done
IFS=$oldifs

for role in "$@"; do
    san="DNS:$role"
    [ "$role" = router ] && san="$san,$router_san"
    cat > "$tmp/ext.cnf" <<EXT
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$san
EXT
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$dir/$role.key" 2>/dev/null
    openssl req -new -key "$dir/$role.key" -subj "/O=covfleet/CN=$role" -out "$tmp/$role.csr"
    openssl x509 -req -in "$tmp/$role.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" -CAcreateserial \
        -CAserial "$tmp/ca.srl" -days "$days" -sha256 -extfile "$tmp/ext.cnf" -out "$dir/$role.pem" 2>/dev/null
    chmod 0640 "$dir/$role.key"
    chmod 0644 "$dir/$role.pem"
    echo "make-certs: $dir/$role.pem (CN=$role, $san)"
done

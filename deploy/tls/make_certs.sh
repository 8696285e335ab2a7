#!/usr/bin/env bash
# make_certs.sh DIR [NAMES...]: a private CA, one key + certificate per opal identity, and one
# complete zenoh config per process, for TLS with mutual authentication (mTLS) and the ACL.
#
#   DIR/ca.pem, DIR/ca.key                  the CA every process trusts (root_ca_certificate)
#   DIR/<name>.pem, DIR/<name>.key          CN=<name>, signed by the CA, serverAuth + clientAuth,
#                                           subjectAltName IP:127.0.0.1, DNS:localhost (+ $OPAL_TLS_IPS)
#   DIR/router.json5                        the router session: listens on tls/HOST:PORT, mTLS, the ACL
#                                           (rendered from deploy/tls/router.json5)
#   DIR/<name>.json5                        a client of that router presenting <name>'s certificate
#                                           (rendered from deploy/tls/service.json5)
#   DIR/rogue-ca.pem, DIR/rogue.{pem,key}   an untrusted CA and a certificate it signed (CN=nlu:
#   DIR/rogue.json5                         an impersonation attempt), for negative tests
#
# NAMES default to: router recorder nlu grounding selection policy trainer simulator gateway swap
# replay bench ("router" is always included). Environment:
#   OPAL_TLS_PORT   port of the router's TLS endpoint (default 7448)
#   OPAL_TLS_HOST   address the services connect to (default 127.0.0.1)
#   OPAL_TLS_LISTEN_HOST  address the router listens on (default $OPAL_TLS_HOST)
#   OPAL_TLS_IPS    extra IP addresses for every certificate's subjectAltName, space separated
#                   (e.g. "10.77.0.1 10.77.0.2" for network-namespace tests)
#   OPAL_TLS_DAYS   validity of new certificates (default 825)
#   OPENSSL         openssl binary (default /usr/bin/openssl, else the one on PATH)
#
# Idempotent: an existing CA is kept; a certificate is re-issued only when it is missing, is not
# signed by DIR/ca.pem, or its subjectAltName list changed; the json5 files are always re-rendered.
set -euo pipefail

if [[ $# -lt 1 || $1 == -h || $1 == --help ]]; then
  sed -n '2,27p' "$0" | sed 's/^# \{0,1\}//'
  exit $(( $# < 1 ? 2 : 0 ))
fi

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
dir=$1
shift
names=("$@")
if [[ ${#names[@]} -eq 0 ]]; then
  names=(router recorder nlu grounding selection policy trainer simulator gateway swap replay bench)
fi
openssl=${OPENSSL:-/usr/bin/openssl}
[[ -x $openssl ]] || openssl=$(command -v openssl)
port=${OPAL_TLS_PORT:-7448}
host=${OPAL_TLS_HOST:-127.0.0.1}
listen_host=${OPAL_TLS_LISTEN_HOST:-$host}
days=${OPAL_TLS_DAYS:-825}
read -r -a extra_ips <<< "${OPAL_TLS_IPS:-}"

[[ $port =~ ^[0-9]+$ ]] || { echo "OPAL_TLS_PORT must be a number, got '$port'" >&2; exit 2; }
for name in "${names[@]}"; do
  [[ $name =~ ^[A-Za-z0-9][A-Za-z0-9_.-]*$ ]] || { echo "bad name '$name'" >&2; exit 2; }
done
for ip in "${extra_ips[@]}"; do
  [[ $ip =~ ^[0-9a-fA-F:.]+$ ]] || { echo "OPAL_TLS_IPS: '$ip' is not an IP address" >&2; exit 2; }
done

umask 077
mkdir -p "$dir"
dir=$(cd "$dir" && pwd)
case $dir in *'"'*|*'\'*) echo "DIR must not contain quotes or backslashes: $dir" >&2; exit 2;; esac

# subjectAltName shared by every certificate
san="IP:127.0.0.1,DNS:localhost"
for ip in "${extra_ips[@]}"; do
  [[ $ip == 127.0.0.1 ]] || san+=",IP:$ip"
done
[[ $host =~ ^[0-9a-fA-F:.]+$ ]] || san+=",DNS:$host"  # a host name in OPAL_TLS_HOST
case ",$san," in *",IP:$host,"*|*",DNS:$host,"*) ;; *) san+=",IP:$host";; esac

new_key() {  # EC P-256, PKCS#8 PEM
  "$openssl" genpkey -quiet -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null \
    || "$openssl" genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1"
  chmod 600 "$1"
}

new_ca() {  # new_ca KEY CERT CN
  new_key "$1"
  "$openssl" req -x509 -new -batch -key "$1" -out "$2" -days 3650 -sha256 -subj "/O=opal/CN=$3" \
    -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -addext "subjectKeyIdentifier=hash" >/dev/null
  chmod 644 "$2"
}

issue() {  # issue CA_KEY CA_CERT KEY CERT CN SAN
  local ext
  ext=$(mktemp)
  printf '%s\n' \
    "basicConstraints=critical,CA:FALSE" \
    "keyUsage=critical,digitalSignature" \
    "extendedKeyUsage=serverAuth,clientAuth" \
    "subjectKeyIdentifier=hash" \
    "authorityKeyIdentifier=keyid" \
    "subjectAltName=$6" > "$ext"
  [[ -s $3 ]] || new_key "$3"
  "$openssl" req -new -batch -key "$3" -subj "/O=opal/CN=$5" \
    | "$openssl" x509 -req -CA "$2" -CAkey "$1" -CAcreateserial -days "$days" -sha256 \
        -extfile "$ext" -out "$4" 2>/dev/null
  rm -f "$ext"
  chmod 644 "$4"
  printf '%s\n' "$6" > "$4.san"
}

current() {  # current CA_CERT CERT SAN: the certificate exists, verifies against CA_CERT, same SAN
  [[ -s $2 && -s ${2%.pem}.key && -s $2.san ]] || return 1
  [[ $(cat "$2.san") == "$3" ]] || return 1
  "$openssl" verify -CAfile "$1" "$2" >/dev/null 2>&1
}

render() {  # render TEMPLATE OUT NAME: fill the @...@ placeholders of a deploy/tls template
  local text
  text=$(<"$1")
  text=${text//@TLS_DIR@/"$dir"}
  text=${text//@NAME@/"$3"}
  text=${text//@HOST@/"$host"}
  text=${text//@LISTEN_HOST@/"$listen_host"}
  text=${text//@PORT@/"$port"}
  printf '%s\n' "$text" > "$2.tmp"
  chmod 644 "$2.tmp"
  mv "$2.tmp" "$2"
}

[[ -s $dir/ca.key && -s $dir/ca.pem ]] || new_ca "$dir/ca.key" "$dir/ca.pem" "opal CA"
[[ -s $dir/rogue-ca.key && -s $dir/rogue-ca.pem ]] || new_ca "$dir/rogue-ca.key" "$dir/rogue-ca.pem" "rogue CA"

declare -A seen=()
made=()
for name in router "${names[@]}"; do
  [[ -z ${seen[$name]:-} ]] || continue
  seen[$name]=1
  made+=("$name")
  current "$dir/ca.pem" "$dir/$name.pem" "$san" \
    || issue "$dir/ca.key" "$dir/ca.pem" "$dir/$name.key" "$dir/$name.pem" "$name" "$san"
  if [[ $name == router ]]; then
    render "$here/router.json5" "$dir/router.json5" router
  else
    render "$here/service.json5" "$dir/$name.json5" "$name"
  fi
done
# the rogue: claims to be nlu, signed by a CA the router does not trust
current "$dir/rogue-ca.pem" "$dir/rogue.pem" "$san" \
  || issue "$dir/rogue-ca.key" "$dir/rogue-ca.pem" "$dir/rogue.key" "$dir/rogue.pem" nlu "$san"
render "$here/service.json5" "$dir/rogue.json5" rogue
rm -f "$dir"/*.srl

echo "opal TLS material in $dir: CA ca.pem; identities: ${made[*]}; router tls/$listen_host:$port"

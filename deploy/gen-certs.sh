#!/usr/bin/env bash
# gen-certs.sh: the certificates of one fairway site (a private CA, the router, and one client
# certificate per identity). Needs only openssl. Keys are ECDSA P-256 (PKCS#8 PEM), which Zenoh's TLS
# (rustls) accepts.
#
#   deploy/gen-certs.sh DIR [--site NAME] [--san IP:ADDR|DNS:NAME]... [--days N] [--renew] [ID...]
#
#   DIR        where the files go (created, mode 700): ca.pem ca.key router.pem router.key ID.pem ID.key
#   --site N   the site's name, written into the CA's name when the CA is created: every CA gets its own name,
#              "fairway CA N XXXXXXXX" (8 random hex digits), so that no two sites' CAs can be mistaken for each
#              other (a certificate from another site is then refused as UnknownIssuer)
#   --san X    a subjectAltName of the router certificate, e.g. --san IP:192.168.10.2 --san DNS:clubhouse.lan.
#              The address the carts use in their endpoint (tls/ADDRESS:PORT) must be one of these.
#              Needed when router.pem is (re)issued; repeat for several names.
#   --days N   validity of the router and client certificates (default 825); the CA gets 10 years
#   --renew    issue a new key and certificate even where one exists (rotation). Applies to the router
#              (when --san is given) and to every ID listed. Without it existing files are kept.
#   ID...      client identities: the dispatcher id, each cart id, each kiosk and operator id. The certificate's
#              common name (CN) is the id; the router's access control matches it.
#
# The CA is created once and reused: adding a cart later is `gen-certs.sh DIR cart-07`.
# Keep ca.key off the course computers (only ca.pem is needed there).
set -euo pipefail
umask 077

usage() { awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0" >&2; exit 2; }
die() { echo "gen-certs.sh: $1" >&2; exit "${2:-2}"; }

DIR="" DAYS=825 RENEW=0 SITE="site"
SANS=() IDS=()
while [ $# -gt 0 ]; do
  case "$1" in
    --san) [ $# -ge 2 ] || usage; SANS+=("$2"); shift 2 ;;
    --site) [ $# -ge 2 ] || usage; SITE="$2"; shift 2 ;;
    --days) [ $# -ge 2 ] || usage; DAYS="$2"; shift 2 ;;
    --renew) RENEW=1; shift ;;
    -h|--help) usage ;;
    -*) echo "gen-certs.sh: unknown option $1" >&2; usage ;;
    *) if [ -z "$DIR" ]; then DIR="$1"; else IDS+=("$1"); fi; shift ;;
  esac
done
[ -n "$DIR" ] || usage
command -v openssl >/dev/null || die "openssl is not installed" 3
case "$DAYS" in ''|*[!0-9]*) die "--days wants a number of days" ;; esac

# Deployed ids are protocol ids (schemas/fields.py) that are also valid DNS labels, because each one is the
# certificate's CN and DNS subjectAltName: 1-64 of A-Z a-z 0-9 . -, starting with a letter or digit.
ID_RE='^[A-Za-z0-9][A-Za-z0-9.-]{0,63}$'
for id in "${IDS[@]+"${IDS[@]}"}"; do
  [[ "$id" =~ $ID_RE ]] || die "'$id' is not a usable id (A-Z a-z 0-9 . - only, starting with a letter or digit)"
  [ "$id" != "router" ] && [ "$id" != "ca" ] || die "'$id' is reserved (a file name of the router or the CA)"
done
[[ "$SITE" =~ $ID_RE ]] || die "--site '$SITE' is not a usable site name (A-Z a-z 0-9 . - only)"
for san in "${SANS[@]+"${SANS[@]}"}"; do
  [[ "$san" =~ ^(IP|DNS):[A-Za-z0-9.:-]+$ ]] || die "--san $san: use IP:ADDR or DNS:NAME"
done

if [ ${#SANS[@]} -eq 0 ] && [ ! -s "$DIR/router.pem" ]; then
  die "no router certificate yet: give its address with --san IP:ADDR and/or --san DNS:NAME"
fi

mkdir -p "$DIR"
chmod 700 "$DIR"
cd "$DIR"
TMP="$PWD/$(mktemp -d .gen-certs.XXXXXX)"   # inside DIR: keys never leave it, mv is atomic
trap 'rm -rf "$TMP"' EXIT
# run a command quietly; on failure show what it printed and stop
quiet() { "$@" >"$TMP/out" 2>&1 || { cat "$TMP/out" >&2; echo "gen-certs.sh: failed: $*" >&2; exit 1; }; }

# 1. the site CA (once)
if [ ! -s ca.pem ] || [ ! -s ca.key ]; then
  [ ! -e ca.pem ] && [ ! -e ca.key ] || die "only one of ca.pem and ca.key exists in $DIR; refusing to replace the CA" 1
  CA_CN="fairway CA $SITE $(openssl rand -hex 4)"  # unique per CA: no two sites share an issuer name
  quiet openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -sha256 -nodes -days 3650 \
    -keyout ca.key -out ca.pem -subj "/CN=$CA_CN" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign"
  echo "created the CA \"$CA_CN\": $DIR/ca.pem (keep $DIR/ca.key safe and off the course computers)"
fi

# issue NAME CN EKU SAN: a key and a certificate signed by the CA
issue() {
  local name="$1" cn="$2" eku="$3" san="$4"
  quiet openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -sha256 -nodes -keyout "$TMP/$name.key" \
    -out "$TMP/$name.csr" -subj "/CN=$cn"
  printf '%s\n' "basicConstraints=critical,CA:FALSE" "keyUsage=critical,digitalSignature" \
    "extendedKeyUsage=$eku" "subjectAltName=$san" > "$TMP/$name.ext"
  quiet openssl x509 -req -in "$TMP/$name.csr" -CA ca.pem -CAkey ca.key -CAcreateserial \
    -out "$TMP/$name.pem" -days "$DAYS" -sha256 -extfile "$TMP/$name.ext"
  quiet openssl verify -CAfile ca.pem "$TMP/$name.pem"
  chmod 600 "$TMP/$name.key"
  chmod 644 "$TMP/$name.pem"
  mv -f "$TMP/$name.key" "$name.key"   # key first: a crash never leaves a new cert with an old key
  mv -f "$TMP/$name.pem" "$name.pem"
  echo "issued $DIR/$name.pem (CN=$cn, $san, $DAYS days)"
}

# 2. the router (server) certificate
if [ ${#SANS[@]} -gt 0 ]; then
  if [ ! -s router.pem ] || [ "$RENEW" = 1 ]; then
    issue router router "serverAuth" "$(IFS=,; echo "${SANS[*]}")"
  else
    echo "kept $DIR/router.pem (pass --renew to issue a new one)"
  fi
fi

# 3. one client certificate per identity (CN = id)
for id in "${IDS[@]+"${IDS[@]}"}"; do
  if [ ! -s "$id.pem" ] || [ "$RENEW" = 1 ]; then
    issue "$id" "$id" "clientAuth" "DNS:$id"
  else
    echo "kept $DIR/$id.pem (pass --renew to issue a new one)"
  fi
done
chmod 644 ca.pem
rm -f ca.srl

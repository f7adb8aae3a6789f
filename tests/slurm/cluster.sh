#!/usr/bin/env bash
# A one-node SLURM cluster on this machine, every file of it under one directory, to try a sweep on
# before a real cluster (and what the SLURM tests run on):
#
#   bash tests/slurm/cluster.sh start DIR    # install what is missing, start it, print the line to export
#   export SLURM_CONF=DIR/etc/slurm.conf     # then sbatch, squeue, sacct and sweep.py --executor slurm use it
#   bash tests/slurm/cluster.sh stop DIR     # stop the daemons it started, by their pids
#
# It runs munged, MariaDB (database slurm_acct_db), slurmdbd, slurmctld and slurmd as the calling user
# (root: the daemons need it), the node named `hostname -s` with CPUs=2, partition "debug", accounting
# through slurmdbd (sacct), proctrack/linuxproc and task/none (no cgroups needed). Ports are free ones
# of the loopback address, chosen at start. Debian's slurm-wlm, slurmdbd, mariadb-server and munge are
# installed with apt-get where they are missing (about 80 s); exit status 3 when they cannot be.
set -euo pipefail

cmd=${1:-}
D=$(realpath -m "${2:-/tmp/aca-slurm}")
case "$cmd" in
start | stop) ;;
*) echo "usage: bash tests/slurm/cluster.sh start|stop [DIR]" >&2; exit 2 ;;
esac

stop_all() {
    for name in slurmd slurmctld slurmdbd mariadb munged; do
        f="$D/run/$name.pid"
        [ -s "$f" ] || continue
        pid=$(cat "$f")
        if kill -0 "$pid" 2>/dev/null; then
            kill "$pid" 2>/dev/null || true
            for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
            kill -9 "$pid" 2>/dev/null || true
        fi
        rm -f "$f"
    done
}

if [ "$cmd" = stop ]; then
    stop_all
    echo "stopped the cluster in $D"
    exit 0
fi

need=()
for pair in slurmctld:slurm-wlm slurmd:slurm-wlm slurmdbd:slurmdbd mariadbd:mariadb-server munged:munge; do
    command -v "${pair%%:*}" >/dev/null 2>&1 || PATH="$PATH:/usr/sbin" command -v "${pair%%:*}" >/dev/null 2>&1 \
        || need+=("${pair#*:}")
done
export PATH="$PATH:/usr/sbin"
if [ ${#need[@]} -gt 0 ]; then
    if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
        echo "cluster.sh: ${need[*]} missing, and apt-get cannot install them here (root and apt-get needed)" >&2
        exit 3
    fi
    echo "installing ${need[*]} (apt-get) ..." >&2
    if ! { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
        $(printf '%s\n' "${need[@]}" | sort -u) ; } >"${TMPDIR:-/tmp}/aca-slurm-apt.log" 2>&1; then
        echo "cluster.sh: apt-get could not install ${need[*]} (see ${TMPDIR:-/tmp}/aca-slurm-apt.log)" >&2
        exit 3
    fi
fi

stop_all  # a cluster left running in DIR by an earlier start
mkdir -p "$D"/{etc,run,log,state,spool,munge,mysql}
host=$(hostname -s)
me=$(id -un)
free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
P_DB=$(free_port); P_DBD=$(free_port); P_CTLD=$(free_port); P_SLURMD=$(free_port)

wait_for() {  # wait_for SECONDS DESCRIPTION COMMAND...
    local t=$1 what=$2; shift 2
    for _ in $(seq $((t * 10))); do "$@" >/dev/null 2>&1 && return 0; sleep 0.1; done
    echo "cluster.sh: $what did not come up within $t s (logs in $D/log)" >&2
    exit 1
}

# munge: its own key and socket
[ -s "$D/munge/munge.key" ] || { dd if=/dev/urandom of="$D/munge/munge.key" bs=1024 count=1 status=none; }
chmod 700 "$D/munge"; chmod 400 "$D/munge/munge.key"
munged --force --key-file="$D/munge/munge.key" --socket="$D/munge/munge.socket" --pid-file="$D/run/munged.pid" \
    --log-file="$D/log/munged.log" --seed-file="$D/munge/munge.seed"
wait_for 10 munged test -S "$D/munge/munge.socket"

# MariaDB on the loopback address, the accounting database and its user
if [ ! -d "$D/mysql/mysql" ]; then
    mariadb-install-db --datadir="$D/mysql" --user="$me" --auth-root-authentication-method=socket \
        >"$D/log/mariadb-install.log" 2>&1
fi
mariadbd --datadir="$D/mysql" --socket="$D/run/mysql.sock" --pid-file="$D/run/mariadb.pid" --port="$P_DB" \
    --bind-address=127.0.0.1 --user="$me" --log-error="$D/log/mariadb.log" --skip-log-bin >/dev/null 2>&1 &
wait_for 60 MariaDB mariadb --socket="$D/run/mysql.sock" -u "$me" -e "select 1"
mariadb --socket="$D/run/mysql.sock" -u "$me" <<SQL
CREATE DATABASE IF NOT EXISTS slurm_acct_db;
CREATE USER IF NOT EXISTS 'slurm'@'127.0.0.1' IDENTIFIED BY 'aca-slurm';
CREATE USER IF NOT EXISTS 'slurm'@'localhost' IDENTIFIED BY 'aca-slurm';
GRANT ALL ON slurm_acct_db.* TO 'slurm'@'127.0.0.1';
GRANT ALL ON slurm_acct_db.* TO 'slurm'@'localhost';
FLUSH PRIVILEGES;
SQL

auth="AuthType=auth/munge
AuthInfo=socket=$D/munge/munge.socket"
cat >"$D/etc/slurmdbd.conf" <<EOF
$auth
DbdHost=localhost
DbdAddr=127.0.0.1
DbdPort=$P_DBD
SlurmUser=$me
StorageType=accounting_storage/mysql
StorageHost=127.0.0.1
StoragePort=$P_DB
StorageUser=slurm
StoragePass=aca-slurm
StorageLoc=slurm_acct_db
PidFile=$D/run/slurmdbd.pid
LogFile=$D/log/slurmdbd.log
EOF
chmod 600 "$D/etc/slurmdbd.conf"

cat >"$D/etc/slurm.conf" <<EOF
ClusterName=aca
SlurmctldHost=$host(127.0.0.1)
SlurmctldPort=$P_CTLD
SlurmdPort=$P_SLURMD
$auth
SlurmUser=$me
SlurmdUser=$me
StateSaveLocation=$D/state
SlurmdSpoolDir=$D/spool
SlurmctldPidFile=$D/run/slurmctld.pid
SlurmdPidFile=$D/run/slurmd.pid
SlurmctldLogFile=$D/log/slurmctld.log
SlurmdLogFile=$D/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
AccountingStorageType=accounting_storage/slurmdbd
AccountingStorageHost=127.0.0.1
AccountingStoragePort=$P_DBD
AccountingStoragePass=$D/munge/munge.socket
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
MpiDefault=none
ReturnToService=2
SlurmctldTimeout=30
SlurmdTimeout=30
InactiveLimit=0
KillWait=5
MinJobAge=600
OverTimeLimit=0
JobRequeue=1
SchedulerParameters=defer_batch=0
NodeName=$host NodeAddr=127.0.0.1 CPUs=2 RealMemory=2000 State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
EOF
export SLURM_CONF="$D/etc/slurm.conf"

slurmdbd  # reads slurmdbd.conf beside $SLURM_CONF
wait_for 30 slurmdbd sacctmgr -n list cluster
sacctmgr -i add cluster aca >/dev/null 2>&1 || true
slurmctld -f "$D/etc/slurm.conf"
wait_for 30 slurmctld scontrol ping
slurmd -f "$D/etc/slurm.conf" -N "$host"
wait_for 60 "the node" sh -c "sinfo -h -N -o %T | grep -Eq '^(idle|mixed|allocated)'"
echo "export SLURM_CONF=$D/etc/slurm.conf"

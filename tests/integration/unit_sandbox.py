"""Run a command inside the sandbox of railcal@.service, rebuilt without systemd (tests only).

No systemd runs as PID 1 on the test host nor in the VM, so this applies the unit's directives
the way systemd's executor does, from the same definitions:

- SystemCallFilter=@system-service, ~@privileged @resources, SystemCallErrorNumber=EPERM: a
  seccomp allow-list (libseccomp through ctypes) from ``systemd-analyze syscall-filter``; any
  other call fails with EPERM. Loaded last, as systemd does (it forbids seccomp() itself).
- MemoryDenyWriteExecute=yes: systemd 252's seccomp rules, mmap(W|X), mprotect(X),
  pkey_mprotect(X), shmat(SHM_EXEC) -> EPERM.
- RestrictAddressFamilies=AF_CAN AF_UNIX: socket() of any other family -> EAFNOSUPPORT.
- SystemCallArchitectures=native: the filters hold the native ABI only (others are killed).
- DynamicUser=, CapabilityBoundingSet=, NoNewPrivileges=, UMask=0077: setpriv to nobody with no
  capabilities and no_new_privs; umask 077.
- PrivateUsers=yes: a user namespace mapping only the service's uid.
- ProtectProc=invisible, ProcSubset=pid: a new pid namespace, /proc mounted
  ``hidepid=invisible,subset=pid``.
- ProtectSystem=strict: / remounted read-only; only the StateDirectory bind is writable.
- StateDirectory=railcal/NAME: ``--state HOSTDIR`` (owned by nobody, 0700) at /var/lib/railcal/NAME.
- PrivateTmp=yes: empty tmpfs on /tmp and /var/tmp.
- ProtectHome=yes: empty tmpfs on /home and /root; the test venv's Python (pyenv under /root) is
  shown read-only at its own path, as BindReadOnlyPaths= would (a bench install has it in /usr,
  which install-service checks).

Not rebuilt: PrivateDevices=, ProtectKernel*=, ProtectClock=, LockPersonality=,
RestrictNamespaces= (they forbid what railcal never does, with EPERM: a daemon that did would fail
loudly, not silently). All mounts happen in a new mount namespace; the script refuses to run in
the caller's.

Usage (as root)::

    python unit_sandbox.py --state HOSTDIR --name NAME [--notify HOSTDIR] -- COMMAND ARGS...

``--notify HOSTDIR`` is bind-mounted at /run/notify (point NOTIFY_SOCKET there).
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import errno
import os
import re
import shutil
import subprocess
import sys

NOBODY = 65534
SCMP_ACT_ALLOW = 0x7FFF0000
SCMP_CMP_EQ, SCMP_CMP_GE, SCMP_CMP_MASKED_EQ = 4, 5, 7
PROT_WRITE, PROT_EXEC, SHM_EXEC = 0x2, 0x4, 0o100000
AF_UNIX, AF_CAN, AF_MAX = 1, 29, 46


def scmp_act_errno(code: int) -> int:
    return 0x00050000 | (code & 0xFFFF)


class ArgCmp(ctypes.Structure):
    _fields_ = [("arg", ctypes.c_uint), ("op", ctypes.c_int), ("datum_a", ctypes.c_uint64),
                ("datum_b", ctypes.c_uint64)]


def _libseccomp():
    lib = ctypes.CDLL(ctypes.util.find_library("seccomp") or "libseccomp.so.2", use_errno=True)
    lib.seccomp_init.restype = ctypes.c_void_p
    lib.seccomp_init.argtypes = [ctypes.c_uint32]
    lib.seccomp_rule_add_array.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int, ctypes.c_uint,
                                           ctypes.POINTER(ArgCmp)]
    lib.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]
    lib.seccomp_load.argtypes = [ctypes.c_void_p]
    lib.seccomp_release.argtypes = [ctypes.c_void_p]
    return lib


def syscall_groups() -> dict[str, list[str]]:
    """``systemd-analyze syscall-filter``: group name -> members (names and @groups)."""
    out = subprocess.run(["systemd-analyze", "syscall-filter", "--no-pager"], capture_output=True, text=True,
                         check=True).stdout
    groups: dict[str, list[str]] = {}
    current = None
    for line in out.splitlines():
        if line.startswith("@"):
            current = line.strip()
            groups[current] = []
        elif current and line.startswith("    ") and not line.strip().startswith("#"):
            groups[current].append(line.strip())
    return groups


def expand(names: list[str], groups: dict[str, list[str]]) -> set[str]:
    out: set[str] = set()
    for n in names:
        out |= expand(groups[n], groups) if n.startswith("@") else {n}
    return out


def allowed_syscalls() -> set[str]:
    """SystemCallFilter=@system-service then SystemCallFilter=~@privileged @resources."""
    g = syscall_groups()
    allow = expand(["@system-service"], g) - expand(["@privileged", "@resources"], g)
    # systemd always permits these in allow-list mode (systemd.exec(5), SystemCallFilter=)
    return allow | {"execve", "exit", "exit_group", "getrlimit", "rt_sigreturn", "sigreturn"}


def apply_filters() -> None:
    """Load the three seccomp filters of the unit into this process (they survive execve)."""
    lib = _libseccomp()

    def build(default: int) -> int:
        ctx = lib.seccomp_init(default)
        if not ctx:
            raise OSError("seccomp_init failed")
        return ctx

    def rule(ctx: int, action: int, name: str, *cmps: tuple[int, int, int, int]) -> None:
        nr = lib.seccomp_syscall_resolve_name(name.encode())
        if nr < 0:  # not a syscall of this architecture (arm_fadvise64_64, mmap2, ...)
            return
        arr = (ArgCmp * max(1, len(cmps)))(*[ArgCmp(*c) for c in cmps])
        rc = lib.seccomp_rule_add_array(ctx, action, nr, len(cmps), arr)
        if rc < 0:
            raise OSError(-rc, f"seccomp_rule_add({name}): {os.strerror(-rc)}")

    def load(ctx: int) -> None:
        rc = lib.seccomp_load(ctx)
        lib.seccomp_release(ctx)
        if rc < 0:
            raise OSError(-rc, f"seccomp_load: {os.strerror(-rc)}")

    eperm = scmp_act_errno(errno.EPERM)
    # MemoryDenyWriteExecute=yes (systemd 252, src/shared/seccomp-util.c)
    ctx = build(SCMP_ACT_ALLOW)
    rule(ctx, eperm, "mmap", (2, SCMP_CMP_MASKED_EQ, PROT_EXEC | PROT_WRITE, PROT_EXEC | PROT_WRITE))
    rule(ctx, eperm, "mprotect", (2, SCMP_CMP_MASKED_EQ, PROT_EXEC, PROT_EXEC))
    rule(ctx, eperm, "pkey_mprotect", (2, SCMP_CMP_MASKED_EQ, PROT_EXEC, PROT_EXEC))
    rule(ctx, eperm, "shmat", (2, SCMP_CMP_MASKED_EQ, SHM_EXEC, SHM_EXEC))
    load(ctx)
    # RestrictAddressFamilies=AF_CAN AF_UNIX
    ctx = build(SCMP_ACT_ALLOW)
    eafnosupport = scmp_act_errno(errno.EAFNOSUPPORT)
    for family in range(0, AF_MAX):
        if family not in (AF_UNIX, AF_CAN):
            rule(ctx, eafnosupport, "socket", (0, SCMP_CMP_EQ, family, 0))
    rule(ctx, eafnosupport, "socket", (0, SCMP_CMP_GE, AF_MAX, 0))
    load(ctx)
    # SystemCallFilter= + SystemCallErrorNumber=EPERM, last as systemd does (it forbids seccomp())
    ctx = build(eperm)
    for name in sorted(allowed_syscalls()):
        rule(ctx, SCMP_ACT_ALLOW, name)
    load(ctx)


# Runs as root inside the new mount namespace only (it refuses to run in the caller's).
# Arguments: HOST_MNTNS STATE NAME NOTIFY N EXPOSE_1 .. EXPOSE_N COMMAND...
MOUNTS = r"""
set -eu
[ "$(readlink /proc/self/ns/mnt)" != "$1" ] || { echo "unit_sandbox: not in a new mount namespace" >&2; exit 99; }
state="$2" name="$3" notify="$4" n="$5"; shift 5
mount -t proc -o nosuid,nodev,noexec,hidepid=invisible,subset=pid proc /proc
mount -t tmpfs -o mode=0755 tmpfs /run
i=0
while [ "$i" -lt "$n" ]; do
  i=$((i + 1)); eval "p=\${$i}"; mkdir -p "/run/expose/$i"; mount --bind "$p" "/run/expose/$i"
done
mount -t tmpfs -o mode=0755 tmpfs /var/lib
mkdir -p "/var/lib/railcal/$name"
mount --bind "$state" "/var/lib/railcal/$name"
if [ -n "$notify" ]; then mkdir /run/notify; mount --bind "$notify" /run/notify; fi
for d in /tmp /var/tmp; do mount -t tmpfs -o mode=1777 tmpfs "$d"; done
for d in /home /root; do mount -t tmpfs -o mode=0755 tmpfs "$d"; done
i=0
while [ "$i" -lt "$n" ]; do
  i=$((i + 1)); eval "p=\${$i}"
  mkdir -p "$p"; mount --bind "/run/expose/$i" "$p"; mount -o remount,bind,ro "$p"
done
shift "$n"
mount -o remount,bind,ro /
mount -o remount,bind,ro /var/lib
mount -o remount,bind,ro /run
exec "$@"
"""


def interpreter_trees() -> list[str]:
    """Trees the test needs that the sandbox hides: a pyenv Python under /root, and the clone itself
    with its venv and the editable install's sources when CI clones under /tmp or /home (a bench
    install lives in /opt or /usr, visible to the unit; BindReadOnlyPaths= would show these)."""
    hidden = ("/tmp", "/var/tmp", "/home", "/root")
    out = set()
    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.realpath(__file__))))
    for p in (sys.base_prefix, sys.prefix, os.path.dirname(os.path.realpath(sys.executable)), repo):
        p = os.path.realpath(p)
        if any(p == h or p.startswith(h + "/") for h in hidden):
            out.add(p)
    return sorted(out)


def outer(args: argparse.Namespace) -> int:
    if os.geteuid() != 0:
        print("unit_sandbox: needs root (namespaces, mounts)", file=sys.stderr)
        return 77
    os.chown(args.state, NOBODY, NOBODY)
    os.chmod(args.state, 0o700)  # StateDirectoryMode=0700, owned by the dynamic user
    inner = [
        "setpriv", f"--reuid={NOBODY}", f"--regid={NOBODY}", "--clear-groups", "--inh-caps=-all",
        "--bounding-set=-all", "--no-new-privs",
        "unshare", "--user", f"--map-user={NOBODY}", f"--map-group={NOBODY}", "--",
        sys.executable, os.path.abspath(__file__), "--inner", "--", *args.command,
    ]
    expose = interpreter_trees() + [os.path.realpath(p) for p in (args.expose or [])]
    host_ns = os.readlink("/proc/self/ns/mnt")
    cmd = ["unshare", "--mount", "--pid", "--fork", "--propagation", "private", "--",
           "sh", "-c", MOUNTS, "sh", host_ns, os.path.realpath(args.state), args.name,
           os.path.realpath(args.notify) if args.notify else "", str(len(expose)), *expose, *inner]
    os.execvp(cmd[0], cmd)
    return 127  # not reached


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--state", help="host directory for the StateDirectory")
    p.add_argument("--name", default="sandbox", help="instance name: /var/lib/railcal/NAME")
    p.add_argument("--notify", help="host directory bind-mounted at /run/notify")
    p.add_argument("--expose", action="append", help="host tree shown read-only at its own path (like "
                   "BindReadOnlyPaths=); the test interpreter's trees are shown anyway")
    p.add_argument("--inner", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("command", nargs=argparse.REMAINDER)
    args = p.parse_args(argv)
    if args.command and args.command[0] == "--":
        args.command = args.command[1:]
    if not args.command:
        p.error("no command")
    if args.inner:
        os.umask(0o077)  # UMask=0077
        apply_filters()
        os.execvp(args.command[0], args.command)
    if not args.state or not re.fullmatch(r"[A-Za-z0-9_.-]+", args.name):
        p.error("--state DIR and a plain --name are required")
    missing = [t for t in ("unshare", "setpriv", "mount", "systemd-analyze") if shutil.which(t) is None]
    if missing:
        print(f"unit_sandbox: missing {' '.join(missing)}", file=sys.stderr)
        return 77
    return outer(args)


def problem() -> str | None:
    """Why the sandbox cannot be built here, or None (for skip reasons)."""
    if sys.platform != "linux":
        return "not Linux"
    if os.geteuid() != 0:
        return "needs root (mount and pid namespaces)"
    for tool in ("unshare", "setpriv", "mount", "systemd-analyze"):
        if shutil.which(tool) is None:
            return f"{tool} not installed"
    if not (ctypes.util.find_library("seccomp") or os.path.exists("/usr/lib/x86_64-linux-gnu/libseccomp.so.2")):
        return "libseccomp not installed"
    probe = subprocess.run(["unshare", "--mount", "--pid", "--fork", "--propagation", "private", "sh", "-c",
                            "mount -t proc -o hidepid=invisible,subset=pid proc /proc && "
                            f"setpriv --reuid={NOBODY} --regid={NOBODY} --clear-groups unshare --user "
                            f"--map-user={NOBODY} --map-group={NOBODY} true"],
                           capture_output=True, text=True)
    if probe.returncode != 0:
        return f"namespaces not available here: {probe.stderr.strip()[:200]}"
    return None


if __name__ == "__main__":
    sys.exit(main())

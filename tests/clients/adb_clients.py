"""Drives `segactl simdevice` with adb clients from PyPI that this project did not write.

adbutils talks to an adb server (`--server-port`), adb-shell straight to the device's TCP port,
signing AUTH with `--adbkey` (an `adb keygen` private key). Prints one JSON object with what
each client saw; tests/it/adb_python.rs checks it against the device. Any client error is a
traceback and a non-zero exit.
"""

import argparse
import hashlib
import io
import json
import pathlib
import sys
import time

import adbutils
from adb_shell.adb_device import AdbDeviceTcp
from adb_shell.auth.sign_pythonrsa import PythonRSASigner


def with_adbutils(port, serial, work):
    client = adbutils.AdbClient(host="127.0.0.1", port=port, socket_timeout=30)
    client.connect(serial, timeout=10)
    # The device answers CNXN after AUTH: wait (with a deadline) until the server lists it.
    deadline = time.time() + 20
    while True:
        states = {d.serial: d.state for d in client.list()}
        if states.get(serial) == "device":
            break
        if time.time() > deadline:
            raise SystemExit(f"adbutils: {serial} never became a device: {states}")
        time.sleep(0.1)
    d = client.device(serial)
    out = {}
    out["shell"] = d.shell("echo hello; getprop ro.product.manufacturer")
    img = d.screenshot()
    out["screenshot_size"] = list(img.size)
    out["window_size"] = list(d.window_size())
    out["rotation"] = d.rotation()
    cur = d.app_current()
    out["app_current"] = [cur.package, cur.activity]
    xml = d.dump_hierarchy()
    out["hierarchy_head"] = xml[:60]
    out["hierarchy_nodes"] = xml.count("<node ")

    payload = bytes(range(256)) * 600  # 150 KiB: several DATA chunks and WRTEs
    pushed = d.sync.push(payload, "/sdcard/Download/from_adbutils.bin")
    out["pushed"] = pushed
    out["read_back_sha256"] = hashlib.sha256(d.sync.read_bytes("/sdcard/Download/from_adbutils.bin")).hexdigest()
    out["payload_sha256"] = hashlib.sha256(payload).hexdigest()
    st = d.sync.stat("/sdcard/Download/from_adbutils.bin")
    out["stat"] = [st.mode, st.size]
    out["listed"] = sorted(f.path for f in d.sync.list("/sdcard/Download"))
    local = work / "pulled_by_adbutils.bin"
    d.sync.pull("/sdcard/Download/from_adbutils.bin", local)
    out["pulled_equal"] = local.read_bytes() == payload
    try:
        d.sync.push(b"x", "/system/evil.bin")
        out["system_push"] = "accepted"
    except adbutils.AdbError as e:
        out["system_push"] = f"refused: {e}"
    try:
        d.sync.read_bytes("/sdcard/../../data/system/packages.xml")
        out["data_pull"] = "accepted"
    except adbutils.AdbError as e:
        out["data_pull"] = f"refused: {e}"
    return out


def with_adb_shell(serial, adbkey, work):
    host, port = serial.rsplit(":", 1)
    dev = AdbDeviceTcp(host, int(port), default_transport_timeout_s=10)
    keys = [PythonRSASigner.FromRSAKeyPath(adbkey)] if adbkey else None
    dev.connect(rsa_keys=keys, auth_timeout_s=10)
    out = {}
    out["shell"] = dev.shell("echo hi from adb-shell; wm size", read_timeout_s=20)
    png = dev.shell("screencap -p", decode=False, read_timeout_s=20)
    out["screencap_magic"] = png[:8].hex()
    local = work / "for_adb_shell.txt"
    local.write_bytes(b"pushed by adb-shell\n" * 1000)
    dev.push(str(local), "/data/local/tmp/from_adb_shell.txt", read_timeout_s=20)
    st = dev.stat("/data/local/tmp/from_adb_shell.txt", read_timeout_s=20)
    out["stat"] = [st[0], st[1]]
    back = io.BytesIO()
    dev.pull("/data/local/tmp/from_adb_shell.txt", back, read_timeout_s=20)
    out["pulled_equal"] = back.getvalue() == local.read_bytes()
    out["listed"] = sorted(e.filename.decode() for e in dev.list("/data/local/tmp", read_timeout_s=20))
    dump = dev.shell("uiautomator dump /sdcard/window_dump.xml", read_timeout_s=20)
    out["dump"] = dump
    xml = io.BytesIO()
    dev.pull("/sdcard/window_dump.xml", xml, read_timeout_s=20)
    out["window_dump_head"] = xml.getvalue()[:60].decode()
    dev.close()
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--server-port", type=int, required=True)
    ap.add_argument("--serial", required=True)
    ap.add_argument("--adbkey")
    ap.add_argument("--work", required=True)
    a = ap.parse_args()
    work = pathlib.Path(a.work)
    result = {
        "adbutils": with_adbutils(a.server_port, a.serial, work),
        "adb_shell": with_adb_shell(a.serial, a.adbkey, work),
    }
    json.dump(result, sys.stdout)


if __name__ == "__main__":
    main()

"""Per-lamp keys: each a digest of exactly what the lamp's products depend on, held compactly."""

import hashlib

import numpy as np

from nightbake.core.lamps import load_lamps
from nightbake.store import keys as K


def test_a_lamps_keys_are_the_digest_of_its_id_profile_and_placement_in_lamp_order(tmp_path):
    (tmp_path / "l.csv").write_text("id,x,y,z,flux_lm,profile,azimuth_deg,tilt_deg\n"
                                    "B,1,2,8,1000,cosine:2,90,5\nA,3,4,6,500,isotropic,0,0\n")
    lamps = load_lamps(tmp_path / "l.csv", np.zeros(2), "isotropic")
    keys, sigs = K.lamp_keys(lamps, "context"), K.aerial_signatures(lamps)

    def reference(k: int, context: str, flux: bool) -> str:  # the key spelt out, one lamp at a time
        row = [*lamps.position[k], lamps.azimuth_deg[k], lamps.tilt_deg[k]] + ([lamps.flux[k]] if flux else [])
        prof = K.profile_digest(lamps.profiles[lamps.profile_index[k]])
        h = hashlib.sha256(context.encode() + lamps.ids[k].encode() + b"\0" + prof.encode()
                           + np.array(row, np.float64).tobytes())
        return h.hexdigest()[:K.KEY_CHARS]
    assert dict(keys.items()) == {"B": reference(0, "context", False), "A": reference(1, "context", False)}
    assert list(keys) == ["B", "A"] and len(keys) == 2 and keys["A"] == keys.at(1) == reference(1, "context", False)
    assert [sigs.at(k) for k in range(2)] == [reference(k, "aerial", True) for k in range(2)]
    assert keys.get("C") is None and "C" not in keys and "A" in keys
    brighter = lamps.subset([0, 1])
    brighter.flux[1] *= 2  # flux moves the aerial signature, not the photon maps' key
    assert K.lamp_keys(brighter, "context")["A"] == keys["A"] and K.aerial_signatures(brighter).at(1) != sigs.at(1)


def test_keys_are_made_as_asked_for_and_the_same_made_one_at_a_time_or_at_once(tmp_path):
    rows = ["id,x,y,z,flux_lm,profile,azimuth_deg"] + [f"L{i},{i * 3.5},{i % 7},{6 + i % 4},{900 + i},cosine:{1 + i % 3},"
                                                        f"{i * 37 % 360}" for i in range(300)]
    (tmp_path / "l.csv").write_text("\n".join(rows) + "\n")
    lamps = load_lamps(tmp_path / "l.csv", np.zeros(2), "isotropic")
    lazy = K.lamp_keys(lamps, "context")
    assert lazy["L250"] and int(lazy._made.sum()) == 1  # a trace of one lamp of a city makes its key only
    order = np.random.default_rng(3).permutation(300)
    by_one = [lazy.at(int(k)) for k in order]
    at_once = K.lamp_keys(lamps, "context").make(order[::-1])
    assert by_one == [at_once.at(int(k)) for k in order] and int(at_once._made.sum()) == 300
    assert len(set(by_one)) == 300 and K.aerial_signatures(lamps).at(5) != lazy.at(5)


def test_the_key_of_a_tiles_lamps_is_the_digest_of_their_keys_in_order(tmp_path):
    (tmp_path / "l.csv").write_text("id,x,y,z,flux_lm\nA,0,0,8,1000\nB,5,0,8,1000\nC,9,0,8,1000\n")
    lamps = load_lamps(tmp_path / "l.csv", np.zeros(2), "isotropic")
    sig = K.aerial_signatures(lamps)
    spelt = hashlib.sha256(b"base" + bytes.fromhex(sig.at(2)) + bytes.fromhex(sig.at(0))).hexdigest()
    assert sig.of_rows("base", [2, 0]) == spelt
    assert len({sig.of_rows("base", [2, 0]), sig.of_rows("base", [0, 2]), sig.of_rows("other", [2, 0]),
                sig.of_rows("base", [2]), sig.of_rows("base", [])}) == 5
    dimmer = lamps.subset([0, 1, 2])
    dimmer.flux[0] /= 2
    assert K.aerial_signatures(dimmer).of_rows("base", [2, 0]) != spelt
    assert K.aerial_signatures(dimmer).of_rows("base", [2, 1]) == sig.of_rows("base", [2, 1])

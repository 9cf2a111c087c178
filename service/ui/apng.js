// The frames of an animated PNG as separate PNG files, for a frame slider: an <img> can play an APNG
// but not show a chosen frame. Reads the cine overlays Registrar writes (worker/imaging/apng.py: every
// frame whole, at offset 0), refusing APNGs whose frames are partial updates.
const SIGNATURE = new Uint8Array([137, 80, 78, 71, 13, 10, 26, 10]);
const ASCII = new TextDecoder("ascii");

let crcTable = null;
function crc32(bytes) {
  if (!crcTable) {
    crcTable = new Uint32Array(256);
    for (let n = 0; n < 256; n += 1) {
      let c = n;
      for (let k = 0; k < 8; k += 1) c = c & 1 ? 0xedb88320 ^ (c >>> 1) : c >>> 1;
      crcTable[n] = c >>> 0;
    }
  }
  let crc = 0xffffffff;
  for (const byte of bytes) crc = crcTable[(crc ^ byte) & 0xff] ^ (crc >>> 8);
  return (crc ^ 0xffffffff) >>> 0;
}

function chunk(type, data) {
  const out = new Uint8Array(12 + data.length);
  const view = new DataView(out.buffer);
  view.setUint32(0, data.length);
  out.set(new TextEncoder().encode(type), 4);
  out.set(data, 8);
  view.setUint32(8 + data.length, crc32(out.subarray(4, 8 + data.length)));
  return out;
}

/** PNG Blobs, one per frame of the APNG in `buffer` (an ArrayBuffer), and each frame's delay in ms. */
export function apngFrames(buffer) {
  const bytes = new Uint8Array(buffer);
  if (bytes.length < 8 || SIGNATURE.some((b, k) => bytes[k] !== b)) throw new Error("not a PNG file");
  const view = new DataView(buffer);
  let header = null;
  const frames = [];
  for (let at = 8; at + 12 <= bytes.length;) {
    const length = view.getUint32(at);
    const type = ASCII.decode(bytes.subarray(at + 4, at + 8));
    const data = bytes.subarray(at + 8, at + 8 + length);
    at += 12 + length;
    if (type === "IHDR") header = data;
    else if (type === "fcTL") {
      const whole = view.getUint32(data.byteOffset + 4) === view.getUint32(header.byteOffset)
        && view.getUint32(data.byteOffset + 8) === view.getUint32(header.byteOffset + 4)
        && view.getUint32(data.byteOffset + 12) === 0 && view.getUint32(data.byteOffset + 16) === 0;
      if (!whole) throw new Error("APNG frames must be whole images");
      const denominator = view.getUint16(data.byteOffset + 22) || 100;
      frames.push({ delayMs: (1000 * view.getUint16(data.byteOffset + 20)) / denominator, parts: [] });
    } else if (type === "IDAT" && frames.length) frames[frames.length - 1].parts.push(data);
    else if (type === "fdAT") frames[frames.length - 1].parts.push(data.subarray(4));
    else if (type === "IEND") break;
  }
  if (!header || !frames.length) throw new Error("not an animated PNG");
  return frames.map(({ delayMs, parts }) => ({
    delayMs,
    blob: new Blob([SIGNATURE, chunk("IHDR", header), ...parts.map((p) => chunk("IDAT", p)), chunk("IEND", new Uint8Array())],
      { type: "image/png" }),
  }));
}

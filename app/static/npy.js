// Minimal reader of NumPy .npy files holding a 1-D structured array of little-endian 4-byte
// fields (what POST /segment?xyz=true answers with Accept: application/x-npy): label <u4,
// reflectivity <f4, alpha <f4, confidence <f4, x <f4, y <f4, z <f4).
//
// parseNpy(arrayBuffer) -> { n, fields: { name: Uint32Array | Float32Array } }: one
// contiguous typed array per field (copied out of the interleaved records once).

const TYPES = { "<u4": Uint32Array, "<i4": Int32Array, "<f4": Float32Array };

export function parseNpy(buffer) {
  const bytes = new Uint8Array(buffer);
  const magic = [0x93, 0x4e, 0x55, 0x4d, 0x50, 0x59];  // \x93NUMPY
  if (bytes.length < 10 || magic.some((b, i) => bytes[i] !== b)) {
    throw new Error("the server answer is not an .npy file");
  }
  const view = new DataView(buffer);
  const major = bytes[6];
  const headerLen = major === 1 ? view.getUint16(8, true) : view.getUint32(8, true);
  const start = major === 1 ? 10 : 12;
  const header = new TextDecoder("latin1").decode(bytes.subarray(start, start + headerLen));
  if (/'fortran_order':\s*True/.test(header)) throw new Error("fortran-ordered npy");
  const shape = /'shape':\s*\((\d+),?\s*\)/.exec(header);
  if (!shape) throw new Error("expected a 1-D npy array");
  const n = Number(shape[1]);
  const descr = [...header.matchAll(/\('([^']+)',\s*'([^']+)'\)/g)].map(m => [m[1], m[2]]);
  if (descr.length === 0) throw new Error("expected a structured npy array");
  const stride = descr.length * 4;
  for (const [, t] of descr) {
    if (!(t in TYPES)) throw new Error(`unsupported npy field type ${t}`);
  }
  const data = start + headerLen;
  if (data + n * stride > buffer.byteLength) throw new Error("truncated npy answer");
  // Little-endian host (every browser platform in use): read 32-bit words through views.
  // The data offset is a multiple of 16 (numpy pads the header), so the word view is aligned.
  const words = stride / 4;
  let u32, f32;
  if (data % 4 === 0) {
    u32 = new Uint32Array(buffer, data, n * words);
    f32 = new Float32Array(buffer, data, n * words);
  } else {
    const copy = buffer.slice(data, data + n * stride);
    u32 = new Uint32Array(copy);
    f32 = new Float32Array(copy);
  }
  const fields = {};
  descr.forEach(([name, t], k) => {
    const Out = TYPES[t];
    const out = new Out(n);
    const src = Out === Float32Array ? f32 : (Out === Uint32Array ? u32 : new Int32Array(u32.buffer, u32.byteOffset, u32.length));
    for (let i = 0, j = k; i < n; i++, j += words) out[i] = src[j];
    fields[name] = out;
  });
  return { n, fields };
}

// One pattern, fetched texel by texel: pixel (x, y) of the window shows texel
// (x, y) - offset of the pattern, black outside it. No sampler exists, so no filtering can
// happen; the texture is R8Unorm and the target an 8-bit UNORM surface, so v/255 goes in and
// v comes out.
struct Placement {
    offset: vec2<i32>,
    size: vec2<i32>,
};

@group(0) @binding(0) var pattern: texture_2d<f32>;
@group(0) @binding(1) var<uniform> placement: Placement;

@vertex
fn vs_main(@builtin(vertex_index) i: u32) -> @builtin(position) vec4<f32> {
    // A triangle that covers the whole target.
    let x = f32(i32(i & 1u) * 4 - 1);
    let y = f32(i32(i >> 1u) * 4 - 1);
    return vec4<f32>(x, y, 0.0, 1.0);
}

@fragment
fn fs_main(@builtin(position) pos: vec4<f32>) -> @location(0) vec4<f32> {
    let p = vec2<i32>(floor(pos.xy)) - placement.offset;
    if (any(p < vec2<i32>(0, 0)) || any(p >= placement.size)) {
        return vec4<f32>(0.0, 0.0, 0.0, 1.0);
    }
    let v = textureLoad(pattern, p, 0).r;
    return vec4<f32>(v, v, v, 1.0);
}

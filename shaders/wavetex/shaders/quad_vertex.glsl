// Full-screen quad in clip space (an orthographic projection of the viewport): draw as a
// 4-vertex GL_TRIANGLE_STRIP, no vertex buffers.
void main() {
    vec2 corner = vec2(float(gl_VertexID & 1), float(gl_VertexID >> 1));
    gl_Position = vec4(corner * 2.0 - 1.0, 0.0, 1.0);
}

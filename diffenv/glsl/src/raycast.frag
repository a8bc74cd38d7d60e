@@HEADER@@
// diffenv export: ray casting of the scene's object (@@DIALECT@@).
uniform samplerCube env;
uniform vec2 resolution;        // viewport size in pixels (W, H)
uniform bool show_object;        // false: the environment only (the background pass for meshes)
@@CAMERA_DECLS@@
@@MATERIAL_DECLS@@
#define MAX_BOUNCES @@MAX_BOUNCES@@
#define REL_EPS @@REL_EPS@@
#define OBJECT_SCALE @@OBJECT_SCALE@@
layout(location = 0) out vec4 frag_color;

@@OPTICS@@

@@PHONG@@

@@GEOMETRY@@

@@SHADE@@

// The ray through this pixel's centre (diffenv.Camera.rays with spp = 1).
vec3 camera_ray() {
    float aspect = resolution.x / resolution.y;
    float x = (2.0 * gl_FragCoord.x / resolution.x - 1.0) * tan_half_fov * aspect;
    float y = (2.0 * gl_FragCoord.y / resolution.y - 1.0) * tan_half_fov;
    return normalize(x * cam_right + y * cam_up - cam_back);
}

@@MAIN@@

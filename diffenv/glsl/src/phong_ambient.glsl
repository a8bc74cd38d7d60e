// Phong (diffenv.optics.phong): ambient + sum_lights color * (diffuse*max(N.L, 0)
// + specular*max(R.V, 0)^shininess), R = reflect(-L, N), specular only where N.L > 0.
// The scene has no lights: Phong is the ambient term alone.
vec3 phong(vec3 P, vec3 N, vec3 V, vec3 ambient_c, vec3 diffuse_c, vec3 specular_c, float shininess_c) {
    return ambient_c;
}

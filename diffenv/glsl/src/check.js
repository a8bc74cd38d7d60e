function checkPrograms(gl, progs) {
  const out = {};
  for (const name of Object.keys(progs)) {
    const [vs, fs] = progs[name];
    const log = [];
    const sh = [[gl.VERTEX_SHADER, vs], [gl.FRAGMENT_SHADER, fs]].map(([type, src]) => {
      const s = gl.createShader(type);
      gl.shaderSource(s, src);
      gl.compileShader(s);
      const stage = type === gl.VERTEX_SHADER ? 'vertex: ' : 'fragment: ';
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) log.push(stage + gl.getShaderInfoLog(s));
      return s;
    });
    let ok = log.length === 0;
    if (ok) {
      const p = gl.createProgram();
      gl.attachShader(p, sh[0]); gl.attachShader(p, sh[1]);
      gl.linkProgram(p);
      if (!gl.getProgramParameter(p, gl.LINK_STATUS)) { ok = false; log.push('link: ' + gl.getProgramInfoLog(p)); }
    }
    out[name] = {ok: ok, log: log.join('\n')};
  }
  return out;
}
function report(obj) {
  const el = document.getElementById('diffenv-result');
  el.textContent = JSON.stringify(obj);
  document.title = 'diffenv:' + (obj.status || 'done');
}

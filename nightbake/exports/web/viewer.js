// nightbake's browser view of an exported city.glb: three.js, orbit controls, an exposure slider.
// Each surface shows its baked light: luminance = albedo × E / π (cd/m²), E read from the lightmap on
// TEXCOORD_1 as its material's extras state (sRGB PNG × scale_lux), tone-mapped as nightbake compose
// does (1 − exp(−exposure · L)). Bundled with three.js into nightbake-viewer.js by `make viewer`.
import {
  Box3, Color, CustomToneMapping, Mesh, MeshBasicMaterial, PerspectiveCamera, Scene, ShaderChunk,
  SphereGeometry, SRGBColorSpace, Vector3, WebGLRenderer,
} from 'three';
import { GLTFLoader } from 'three/examples/jsm/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';

ShaderChunk.tonemapping_pars_fragment = ShaderChunk.tonemapping_pars_fragment.replace(
  'vec3 CustomToneMapping( vec3 color ) { return color; }',
  'vec3 CustomToneMapping( vec3 color ) { return 1.0 - exp( -toneMappingExposure * max( color, 0.0 ) ); }');

const LAMP_HEAD_CD_M2 = 2.0e4;

function lightmapped(parser, material) {
  const lm = material.userData.lightmap;
  if (!lm) return Promise.resolve(material);
  return parser.getDependency('texture', lm.index).then((tex) => {
    tex.colorSpace = SRGBColorSpace;
    tex.channel = lm.texCoord;
    return new MeshBasicMaterial({
      name: material.name, color: material.color, map: material.map, lightMap: tex,
      lightMapIntensity: lm.scale_lux,
    });
  });
}

function show(gltf, renderer, status) {
  const scene = new Scene();
  scene.background = new Color(0, 0, 0);
  const root = gltf.scene;
  root.children.forEach((c) => c.position.set(0, 0, 0)); // the local frame: world offset in extras
  const swaps = [];
  root.traverse((o) => {
    if (o.isMesh) swaps.push(lightmapped(gltf.parser, o.material).then((m) => { o.material = m; }));
    if (o.isLight) { // a luminaire: a small disc of its colour instead of real-time light
      const head = new Mesh(new SphereGeometry(0.3, 12, 8), new MeshBasicMaterial({
        color: o.color.clone().multiplyScalar(LAMP_HEAD_CD_M2) }));
      o.parent.add(head);
      head.position.copy(o.position);
      o.visible = false;
    }
  });
  return Promise.all(swaps).then(() => {
    scene.add(root);
    const box = new Box3().setFromObject(root);
    const centre = box.getCenter(new Vector3());
    const size = box.getSize(new Vector3()).length();
    const camera = new PerspectiveCamera(50, innerWidth / innerHeight, 0.5, 20 * size);
    camera.position.copy(centre).add(new Vector3(-0.45 * size, 0.5 * size, 0.6 * size));
    const controls = new OrbitControls(camera, renderer.domElement);
    controls.target.copy(centre);
    controls.update();
    addEventListener('resize', () => {
      camera.aspect = innerWidth / innerHeight;
      camera.updateProjectionMatrix();
      renderer.setSize(innerWidth, innerHeight);
    });
    renderer.setAnimationLoop(() => { controls.update(); renderer.render(scene, camera); });
    status.textContent = `${gltf.parser.json.nodes.length} nodes · ${gltf.parser.json.extras?.crs ?? ''}`;
    window.nightbakeReady = true;
  });
}

export function start(url) {
  const renderer = new WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(devicePixelRatio);
  renderer.setSize(innerWidth, innerHeight);
  renderer.toneMapping = CustomToneMapping;
  document.body.appendChild(renderer.domElement);
  const slider = document.getElementById('exposure');
  const value = document.getElementById('exposure-value');
  const status = document.getElementById('status');
  const expose = () => {
    renderer.toneMappingExposure = 10 ** Number(slider.value);
    value.textContent = renderer.toneMappingExposure.toPrecision(2);
  };
  slider.addEventListener('input', expose);
  expose();
  const loader = new GLTFLoader();
  const fail = (e) => {
    status.textContent = `${e.message || e} · browsers refuse to read files beside a page opened as file://: ` +
      'drop the .glb here, or serve the folder (python -m http.server)';
  };
  const open = (buffer) => loader.parse(buffer, '', (g) => show(g, renderer, status).catch(fail), fail);
  fetch(url).then((r) => {
    if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
    return r.arrayBuffer();
  }).then(open).catch(fail);
  addEventListener('dragover', (e) => e.preventDefault());
  addEventListener('drop', (e) => {
    e.preventDefault();
    const file = e.dataTransfer.files[0];
    if (file) file.arrayBuffer().then(open);
  });
}

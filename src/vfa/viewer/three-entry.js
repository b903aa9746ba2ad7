// Entry of scripts/build_viewer_three.sh: the three.js names viewer.js uses (global VFA_THREE).
export {
  WebGLRenderer, Scene, PerspectiveCamera, Color, AmbientLight, DirectionalLight, HemisphereLight,
  Box3, Vector3, Matrix4, BufferAttribute, Float32BufferAttribute, MeshBasicMaterial, MeshStandardMaterial,
  SRGBColorSpace, NoToneMapping, DoubleSide, REVISION,
} from 'three';
export { GLTFLoader } from 'three/examples/jsm/loaders/GLTFLoader.js';
export { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';
